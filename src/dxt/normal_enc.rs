//! Normal half of the block encoder (base normal, two 4-bit axes, 2+2-bit
//! indices per texel).
//!
//! The decoded normal of a texel is the direction of `c + cu*U + cv*V`
//! (`c` = base with main component ±1, `cu`, `cv` in {-1, -1/3, 1/3, 1}),
//! a 4x4 parallelogram lattice of directions. The encoder fits that lattice
//! to the target directions by alternating index assignment and weighted
//! least squares (perpendicular distance of each lattice point from its
//! target ray, weighted to approximate the squared angle), from a few
//! deterministic starting lattices, then quantises with compensation (after
//! rounding U the centre and V are refitted, after rounding V the centre).
//! Every candidate is scored with the exact decoder; the one with the
//! largest worst-case cosine wins.

use super::{encode_normal_f64, lattice_normal, unit_target, NORMAL_PLUS_Z};
use glam::Vec3;

type V3 = [f64; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn mul(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: V3) -> Option<V3> {
    let l = dot(a, a);
    (l > 1e-300 && l.is_finite()).then(|| mul(a, 1.0 / l.sqrt()))
}
fn main_axis(a: V3) -> usize {
    let mut m = 0;
    for i in 1..3 {
        if a[i].abs() > a[m].abs() {
            m = i;
        }
    }
    m
}

/// Blend weights for index 0..3.
const W: [f64; 4] = [-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0];

/// Index of the blend weight nearest to `p`.
fn nearest_weight(p: f64) -> u32 {
    let mut best = 0;
    for k in 1..4 {
        if (W[k] - p).abs() < (W[best] - p).abs() {
            best = k;
        }
    }
    best as u32
}

/// Encoded normal half of a block.
#[derive(Clone, Copy)]
pub(super) struct NormalFit {
    pub base: u32,
    pub axes: u32,
    pub uidx: u32,
    pub vidx: u32,
}

/// Per-texel index words (2 bits per texel slot).
#[derive(Clone, Copy)]
struct Indices {
    u: u32,
    v: u32,
}

impl Indices {
    fn weights(&self, slot: usize) -> (f64, f64) {
        (
            W[((self.u >> (2 * slot)) & 3) as usize],
            W[((self.v >> (2 * slot)) & 3) as usize],
        )
    }
}

/// Score of a candidate: (worst cosine, sum of cosines); larger is better,
/// compared lexicographically.
#[derive(Clone, Copy, PartialEq, PartialOrd)]
struct Score(f64, f64);

/// Used texels: slot index and unit target direction.
struct Targets {
    slot: [usize; 16],
    t: [V3; 16],
    tx: [f32; 16],
    ty: [f32; 16],
    tz: [f32; 16],
    n: usize,
}

impl Targets {
    fn iter(&self) -> impl Iterator<Item = (usize, V3)> + '_ {
        (0..self.n).map(|k| (self.slot[k], self.t[k]))
    }
}

/// Quantises an axis (relative to a base with main component 1) with the
/// finest exponent that holds all three components in -8..7 after rounding
/// (exponent 15 with clamping if none does).
fn quantize_axis(x: V3) -> u32 {
    let m = x[0].abs().max(x[1].abs()).max(x[2].abs());
    let mut e = 0u32;
    let scale = |e: u32| f64::from(1u32 << 13) / f64::from(1u32 << e);
    while e < 15 {
        let s = scale(e);
        // Cheap reject, then the exact rounding test.
        if m * s < 8.5 && x.iter().all(|&c| (-8.0..=7.0).contains(&(c * s).round())) {
            break;
        }
        e += 1;
    }
    let s = scale(e);
    // NaN maps to 0 through the `as` cast.
    let q = x.map(|c| (c * s).round().clamp(-8.0, 7.0) as i32);
    e | (((q[2] as u32) & 15) << 4) | (((q[1] as u32) & 15) << 8) | (((q[0] as u32) & 15) << 12)
}

/// Dequantises a 16-bit axis field (inverse of [`quantize_axis`]).
fn dequantize_axis(half: u32) -> V3 {
    let s = f64::from(1u32 << (half & 15)) / f64::from(1u32 << 13);
    let q = |sh: u32| f64::from((((half >> sh) & 15) << 28) as i32 >> 28);
    [q(12) * s, q(8) * s, q(4) * s]
}

/// Lattice directions in structure-of-arrays form (`f32` for a fast,
/// vectorisable search), indexed `iu + 4*iv`.
struct Points {
    x: [f32; 16],
    y: [f32; 16],
    z: [f32; 16],
}

impl Points {
    fn from_fn(mut f: impl FnMut(usize) -> [f32; 3]) -> Points {
        let mut p = Points {
            x: [0.0; 16],
            y: [0.0; 16],
            z: [0.0; 16],
        };
        for k in 0..16 {
            [p.x[k], p.y[k], p.z[k]] = f(k);
        }
        p
    }
}

/// Best of the 16 lattice directions for each target (lowest index on
/// ties); the score uses `f64` dot products of the chosen directions.
fn assign_points(pts: &Points, ts: &Targets) -> (Indices, Score) {
    CNT[1].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    // Search all 16 target lanes at once (unused lanes are ignored).
    let mut best_d = [f32::NEG_INFINITY; 16];
    let mut best = [0u32; 16];
    for j in 0..16 {
        let (px, py, pz) = (pts.x[j], pts.y[j], pts.z[j]);
        for k in 0..16 {
            let d = px * ts.tx[k] + py * ts.ty[k] + pz * ts.tz[k];
            if d > best_d[k] {
                best_d[k] = d;
                best[k] = j as u32;
            }
        }
    }
    let mut idx = Indices { u: 0, v: 0 };
    let mut worst = f64::INFINITY;
    let mut sum = 0.0;
    for k in 0..ts.n {
        let (slot, t) = (ts.slot[k], ts.t[k]);
        let b = best[k] as usize;
        let bd = f64::from(pts.x[b]) * t[0] + f64::from(pts.y[b]) * t[1] + f64::from(pts.z[b]) * t[2];
        idx.u |= (best[k] & 3) << (2 * slot);
        idx.v |= (best[k] >> 2) << (2 * slot);
        worst = worst.min(bd);
        sum += bd;
    }
    (idx, Score(worst, sum))
}

/// Index assignment and score under the exact decoder.
fn assign_exact(base: u32, axes: u32, ts: &Targets) -> (NormalFit, Score) {
    let pts = Points::from_fn(|k| {
        let n: Vec3 = lattice_normal(base, axes, (k & 3) as u32, (k >> 2) as u32);
        n.to_array()
    });
    let (idx, score) = assign_points(&pts, ts);
    (
        NormalFit {
            base,
            axes,
            uidx: idx.u,
            vidx: idx.v,
        },
        score,
    )
}

/// Continuous centre and axes, scaled so that the centre's main component
/// is ±1 (the scale the block format stores the axes in).
#[derive(Clone, Copy)]
struct Lattice {
    c: V3,
    u: V3,
    v: V3,
}

/// Which parameters a least-squares step may change (the centre's main
/// component is always held at ±1).
#[derive(Clone, Copy, PartialEq)]
enum Free {
    /// Centre and both axes (8 unknowns).
    All,
    /// Centre and V (5 unknowns).
    CentreAndV,
    /// Centre only (2 unknowns).
    Centre,
}

/// Relative weight of the currently worst texels in the least squares.
const EMPHASIS: f64 = 1.0;

impl Lattice {
    /// Rescales so that `|c[main]| = 1`; `None` if degenerate.
    fn normalized(self) -> Option<Lattice> {
        let m = self.c[main_axis(self.c)].abs();
        if !(m > 1e-12 && m.is_finite()) {
            return None;
        }
        let k = 1.0 / m;
        let l = Lattice {
            c: mul(self.c, k),
            u: mul(self.u, k),
            v: mul(self.v, k),
        };
        let ok = [l.c, l.u, l.v].iter().flatten().all(|x| x.is_finite());
        ok.then_some(l)
    }

    fn point(&self, cu: f64, cv: f64) -> V3 {
        add(self.c, add(mul(self.u, cu), mul(self.v, cv)))
    }

    /// Index assignment on the unquantised lattice.
    fn assign(&self, ts: &Targets) -> (Indices, Score) {
        let pts = Points::from_fn(|k| {
            normalize(self.point(W[k & 3], W[k >> 2]))
                .unwrap_or([0.0; 3])
                .map(|x| x as f32)
        });
        assign_points(&pts, ts)
    }

    /// Quantisation that compensates as it goes: quantise U, refit centre
    /// and V; quantise V, refit the centre; then encode the centre. Returns
    /// two candidates: one keeping the current V indices, one where V is
    /// re-seeded from the worst residual left after quantising U (so that V
    /// can cancel U's rounding error).
    fn quantize_compensated(&self, idx: Indices, ts: &Targets) -> [(u32, u32); 2] {
        let uh = quantize_axis(self.u);
        let lat = Lattice {
            u: dequantize_axis(uh),
            ..*self
        };
        let finish = |lat: Lattice, idx: Indices| {
            let mut lat = lat.refine(idx, ts, Free::CentreAndV).unwrap_or(lat);
            let vh = quantize_axis(lat.v);
            lat.v = dequantize_axis(vh);
            lat = lat.refine(idx, ts, Free::Centre).unwrap_or(lat);
            (encode_normal_f64(lat.c), uh | (vh << 16))
        };
        let first = finish(lat, idx);

        // Residuals of the U-only points from their target rays.
        let mut worst = [0.0; 3];
        let mut far = -1.0;
        let mut res = [[0.0; 3]; 16];
        for (slot, t) in ts.iter() {
            let p = add(lat.c, mul(lat.u, idx.weights(slot).0));
            let r = sub(mul(t, dot(p, t).max(0.0)), p);
            res[slot] = r;
            let e = dot(r, r) / dot(p, p).max(1e-24);
            if e > far {
                far = e;
                worst = r;
            }
        }
        let ww = dot(worst, worst);
        let mut idx2 = Indices { u: idx.u, v: 0 };
        if ww > 0.0 {
            for (slot, _) in ts.iter() {
                idx2.v |= nearest_weight(dot(res[slot], worst) / ww) << (2 * slot);
            }
        }
        let second = finish(Lattice { v: worst, ..lat }, idx2);
        [first, second]
    }

    /// One weighted least-squares step for a fixed index assignment. Each
    /// target ray is sampled at the projection of its current lattice point
    /// (alternating minimisation of the distance of the points from their
    /// rays); the samples are then fitted with weights
    /// `(1 + EMPHASIS * e/e_max) / |point|^2` (e = current squared sine
    /// error), which approximates the squared angle and leans towards the
    /// worst texels. The system decouples per coordinate with one shared
    /// 3x3 matrix. The centre's main component stays fixed at ±1 (which
    /// anchors the scale); parameters not in `free` stay fixed; a small
    /// ridge towards the current values keeps the system regular.
    fn refine(&self, idx: Indices, ts: &Targets, free: Free) -> Option<Lattice> {
        CNT[0].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let a = main_axis(self.c);
        let mut q = [[0.0; 3]; 16];
        let mut wgt = [0.0; 16];
        let mut err = [0.0; 16];
        let mut coef = [[0.0; 3]; 16];
        let mut emax = 1e-300f64;
        for k in 0..ts.n {
            let (slot, t) = (ts.slot[k], ts.t[k]);
            let (cu, cv) = idx.weights(slot);
            let l = self.point(cu, cv);
            let ll = dot(l, l);
            if !(ll > 1e-24) {
                continue;
            }
            let d = dot(l, t);
            q[k] = mul(t, d.max(1e-3 * ll.sqrt()));
            wgt[k] = 1.0 / ll;
            err[k] = if d > 0.0 { (1.0 - d * d / ll).max(0.0) } else { 1.0 };
            emax = emax.max(err[k]);
            coef[k] = [1.0, cu, cv];
        }
        let mut m = [[0.0; 3]; 3];
        let mut rhs = [[0.0; 3]; 3];
        for k in 0..ts.n {
            let w = wgt[k] * (1.0 + EMPHASIS * err[k] / emax);
            let c = coef[k];
            for r in 0..3 {
                for s in 0..3 {
                    m[r][s] += w * c[r] * c[s];
                }
                rhs[r] = add(rhs[r], mul(q[k], w * c[r]));
            }
        }
        let free_coef = match free {
            Free::All => [true, true, true],
            Free::CentreAndV => [true, false, true],
            Free::Centre => [true, false, false],
        };
        let ridge = 1e-6 * ts.n as f64;
        let mut out = *self;
        for axis in 0..3 {
            let cur = [self.c[axis], self.u[axis], self.v[axis]];
            let mut unknown = [0usize; 3];
            let mut n = 0;
            for p in 0..3 {
                if free_coef[p] && !(p == 0 && axis == a) {
                    unknown[n] = p;
                    n += 1;
                }
            }
            if n == 0 {
                continue;
            }
            let mut sm = [[0f64; 8]; 8];
            let mut sr = [0f64; 8];
            for (r, &p) in unknown[..n].iter().enumerate() {
                sr[r] = rhs[p][axis];
                for fixed in 0..3 {
                    if !unknown[..n].contains(&fixed) {
                        sr[r] -= m[p][fixed] * cur[fixed];
                    }
                }
                for (s, &q) in unknown[..n].iter().enumerate() {
                    sm[r][s] = m[p][q];
                }
                sm[r][r] += ridge;
                sr[r] += ridge * cur[p];
            }
            let z = solve(&mut sm, &mut sr, n)?;
            for (r, &p) in unknown[..n].iter().enumerate() {
                match p {
                    0 => out.c[axis] = z[r],
                    1 => out.u[axis] = z[r],
                    _ => out.v[axis] = z[r],
                }
            }
        }
        out.normalized()
    }
}

/// Gaussian elimination with partial pivoting on the leading `n` x `n`
/// block; `None` if singular.
fn solve(m: &mut [[f64; 8]; 8], rhs: &mut [f64; 8], n: usize) -> Option<[f64; 8]> {
    for col in 0..n {
        let mut piv = col;
        for r in col + 1..n {
            if m[r][col].abs() > m[piv][col].abs() {
                piv = r;
            }
        }
        if !(m[piv][col].abs() > 1e-18) {
            return None;
        }
        m.swap(col, piv);
        rhs.swap(col, piv);
        for r in col + 1..n {
            let f = m[r][col] / m[col][col];
            for s in col..n {
                m[r][s] -= f * m[col][s];
            }
            rhs[r] -= f * rhs[col];
        }
    }
    let mut z = [0f64; 8];
    for r in (0..n).rev() {
        let mut acc = rhs[r];
        for s in r + 1..n {
            acc -= m[r][s] * z[s];
        }
        z[r] = acc / m[r][r];
    }
    z.iter().all(|x| x.is_finite()).then_some(z)
}

/// Given a centre and axis U, the residual of the worst fitted sample
/// (used as the initial V).
fn worst_residual(c: V3, u: V3, qs: &[V3]) -> V3 {
    let uu = dot(u, u);
    let mut v = [0.0; 3];
    let mut far = 0.0;
    for &q in qs {
        let d = sub(q, c);
        let r = if uu > 0.0 {
            sub(d, mul(u, W[nearest_weight(dot(d, u) / uu) as usize]))
        } else {
            d
        };
        if dot(r, r) > far {
            far = dot(r, r);
            v = r;
        }
    }
    v
}

/// Maximum number of continuous refinement steps per starting lattice.
const ITERATIONS: usize = 8;

fn consider<T: Copy>(best: &mut Option<(T, Score)>, x: T, score: Score) {
    if best.as_ref().is_none_or(|(_, s)| score > *s) {
        *best = Some((x, score));
    }
}

/// Encodes the normal half of a block.
pub(super) fn encode_normals(ns: &[Option<Vec3>; 16]) -> NormalFit {
    CNT[2].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut ts = Targets {
        slot: [0; 16],
        t: [[0.0; 3]; 16],
        tx: [0.0; 16],
        ty: [0.0; 16],
        tz: [0.0; 16],
        n: 0,
    };
    for (i, n) in ns.iter().enumerate() {
        if let Some(n) = n {
            ts.slot[ts.n] = i;
            ts.t[ts.n] = unit_target(*n);
            [ts.tx[ts.n], ts.ty[ts.n], ts.tz[ts.n]] = ts.t[ts.n].map(|x| x as f32);
            ts.n += 1;
        }
    }
    if ts.n == 0 {
        return NormalFit {
            base: NORMAL_PLUS_Z,
            axes: 0,
            uidx: 0,
            vidx: 0,
        };
    }
    let targets = &ts.t[..ts.n];

    // Base direction: mean, or the input nearest to it if the mean is short.
    let sum = targets.iter().fold([0.0; 3], |s, &t| add(s, t));
    let sum_len = dot(sum, sum).sqrt();
    let dir = if sum_len >= 0.1 * ts.n as f64 {
        mul(sum, 1.0 / sum_len)
    } else {
        let mut best = targets[0];
        for &t in &targets[1..] {
            if dot(t, sum) > dot(best, sum) {
                best = t;
            }
        }
        best
    };
    let b = mul(dir, 1.0 / dir[main_axis(dir)].abs());
    let b_len = dot(b, b).sqrt();

    // Initial samples on the target rays: on the plane through b
    // perpendicular to it (capped for targets more than 60 degrees away).
    let mut qs = [[0.0; 3]; 16];
    for (q, &t) in qs.iter_mut().zip(targets) {
        *q = mul(t, b_len / dot(t, dir).max(0.5));
    }
    let qs = &qs[..ts.n];

    let mut inits = [None; 6];
    // Reference style: U = farthest sample from the base, V = worst residual.
    {
        let mut u = [0.0; 3];
        let mut far = 0.0;
        for &q in qs {
            let d = sub(q, b);
            if dot(d, d) > far {
                far = dot(d, d);
                u = d;
            }
        }
        inits[0] = Some(Lattice {
            c: b,
            u,
            v: worst_residual(b, u, qs),
        });
    }
    // Centre and U from the farthest pair of samples.
    {
        let mut pair = (0, 0);
        let mut far = -1.0;
        for i in 0..qs.len() {
            for j in i + 1..qs.len() {
                let d = sub(qs[i], qs[j]);
                if dot(d, d) > far {
                    far = dot(d, d);
                    pair = (i, j);
                }
            }
        }
        let c = mul(add(qs[pair.0], qs[pair.1]), 0.5);
        let u = mul(sub(qs[pair.1], qs[pair.0]), 0.5);
        inits[1] = Some(Lattice {
            c,
            u,
            v: worst_residual(c, u, qs),
        });
    }
    // Square lattices around the mean sample in four orientations, sized by
    // the spread of the samples.
    {
        let centre = mul(qs.iter().fold([0.0; 3], |s, &q| add(s, q)), 1.0 / qs.len() as f64);
        let mut e1 = [0.0; 3];
        let mut far = 0.0;
        for &q in qs {
            let d = sub(q, centre);
            if dot(d, d) > far {
                far = dot(d, d);
                e1 = d;
            }
        }
        if let Some(e1) = normalize(e1) {
            let e2 = normalize(cross(dir, e1)).unwrap_or([0.0; 3]);
            let r = far.sqrt() * 0.75;
            for (k, ang) in [0.0f64, 22.5, 45.0, 67.5].into_iter().enumerate() {
                let (s, c) = ang.to_radians().sin_cos();
                let u = add(mul(e1, c * r), mul(e2, s * r));
                let v = add(mul(e1, -s * r), mul(e2, c * r));
                inits[2 + k] = Some(Lattice { c: centre, u, v });
            }
        }
    }

    // Safety net: the base alone (exact for identical normals).
    let (f, s) = assign_exact(encode_normal_f64(dir), 0, &ts);
    let mut best = Some((f, s));
    let mask = knob(&KN[0], "MASK", 63);
    let iters = knob(&KN[1], "IT", 8);
    let pol = knob(&KN[2], "PQ", 2);
    let top = knob(&KN[3], "TOP", 6);
    let mut runs: [Option<(Lattice, Indices, Score)>; 6] = [None; 6];
    for (ii, init) in inits.into_iter().enumerate() {
        if mask & (1 << ii) == 0 {
            continue;
        }
        let Some(mut lat) = init.and_then(Lattice::normalized) else {
            continue;
        };
        let (mut idx, mut score) = lat.assign(&ts);
        for _ in 0..iters {
            let Some(l) = lat.refine(idx, &ts, Free::All) else {
                break;
            };
            let (i, s) = l.assign(&ts);
            if s <= score {
                break;
            }
            (lat, idx, score) = (l, i, s);
        }
        runs[ii] = Some((lat, idx, score));
    }
    // Best continuous fits first (stable order on ties).
    let mut order: [usize; 6] = [0, 1, 2, 3, 4, 5];
    order.sort_by(|&x, &y| {
        let sx = runs[x].map(|r| r.2);
        let sy = runs[y].map(|r| r.2);
        sy.partial_cmp(&sx).unwrap_or(std::cmp::Ordering::Equal)
    });
    for &ri in order.iter().take(top) {
        let Some((lat, mut idx, _)) = runs[ri] else {
            continue;
        };
        // Plain and compensated quantisation, with re-assignment passes.
        let (base, axes) = (
            encode_normal_f64(lat.c),
            quantize_axis(lat.u) | (quantize_axis(lat.v) << 16),
        );
        let (f, s) = assign_exact(base, axes, &ts);
        consider(&mut best, f, s);
        for _ in 0..pol {
            let mut round = None;
            for (base, axes) in lat.quantize_compensated(idx, &ts) {
                let (f, s) = assign_exact(base, axes, &ts);
                consider(&mut best, f, s);
                consider(&mut round, f, s);
            }
            let Some((f, _)) = round else { break };
            idx = Indices {
                u: f.uidx,
                v: f.vidx,
            };
        }
    }
    best.map_or(f, |(fit, _)| fit)
}

pub(super) static CNT: [std::sync::atomic::AtomicUsize; 3] = [std::sync::atomic::AtomicUsize::new(0), std::sync::atomic::AtomicUsize::new(0), std::sync::atomic::AtomicUsize::new(0)];

static KN: [std::sync::OnceLock<usize>; 4] = [const { std::sync::OnceLock::new() }; 4];
fn knob(c: &'static std::sync::OnceLock<usize>, name: &str, d: usize) -> usize {
    *c.get_or_init(|| std::env::var(name).ok().and_then(|x| x.parse().ok()).unwrap_or(d))
}
