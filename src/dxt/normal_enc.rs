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
type M3 = [[f64; 3]; 3];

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

/// Best of the 16 lattice directions (unit, indexed `iu + 4*iv`) for each
/// target; lowest index on ties.
fn assign_points(pts: &[V3; 16], ts: &Targets) -> (Indices, Score) {
    let mut idx = Indices { u: 0, v: 0 };
    let mut worst = f64::INFINITY;
    let mut sum = 0.0;
    for (slot, t) in ts.iter() {
        let mut best = 0;
        let mut best_d = f64::NEG_INFINITY;
        for (k, p) in pts.iter().enumerate() {
            let d = dot(*p, t);
            if d > best_d {
                best_d = d;
                best = k;
            }
        }
        idx.u |= ((best & 3) as u32) << (2 * slot);
        idx.v |= ((best >> 2) as u32) << (2 * slot);
        worst = worst.min(best_d);
        sum += best_d;
    }
    (idx, Score(worst, sum))
}

/// Index assignment and score under the exact decoder.
fn assign_exact(base: u32, axes: u32, ts: &Targets) -> (NormalFit, Score) {
    let pts: [V3; 16] = std::array::from_fn(|k| {
        let n: Vec3 = lattice_normal(base, axes, (k & 3) as u32, (k >> 2) as u32);
        [f64::from(n.x), f64::from(n.y), f64::from(n.z)]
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
        let pts: [V3; 16] = std::array::from_fn(|k| {
            normalize(self.point(W[k & 3], W[k >> 2])).unwrap_or([0.0; 3])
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

    /// One weighted least-squares step for a fixed index assignment,
    /// minimising the distance of each lattice point from its target ray
    /// (perpendicular distance, or the full distance if the point is behind
    /// the ray's origin), weighted by `(1 + EMPHASIS * e/e_max) / |point|^2`
    /// (e = current squared sine error) so that it approximates the squared
    /// angle and leans towards the worst texels. The centre's main component
    /// stays ±1; a small ridge keeps the system regular.
    fn refine(&self, idx: Indices, ts: &Targets, free: Free) -> Option<Lattice> {
        let a = main_axis(self.c);
        let fa = [(a + 1) % 3, (a + 2) % 3];

        // Per texel: projector, projected point, weight, blend weights.
        let mut proj = [[[0.0; 3]; 3]; 16];
        let mut res = [[0.0; 3]; 16];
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
            let p: M3 = if d <= 0.0 {
                [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
            } else {
                std::array::from_fn(|r| {
                    std::array::from_fn(|s| f64::from(u8::from(r == s)) - t[r] * t[s])
                })
            };
            let r = if d <= 0.0 { l } else { sub(l, mul(t, d)) };
            proj[k] = p;
            res[k] = r;
            wgt[k] = 1.0 / ll;
            err[k] = dot(r, r) / ll;
            emax = emax.max(err[k]);
            coef[k] = [1.0, cu, cv];
        }

        // Weighted sums S[pq] = sum w c_p c_q P and R[p] = sum w c_p P l.
        const PAIRS: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];
        let mut sm = [[[0.0; 3]; 3]; 6];
        let mut rv = [[0.0; 3]; 3];
        for k in 0..ts.n {
            let w = wgt[k] * (1.0 + EMPHASIS * err[k] / emax);
            if w == 0.0 {
                continue;
            }
            let c = coef[k];
            for (m, &(p, q)) in PAIRS.iter().enumerate() {
                let f = w * c[p] * c[q];
                for r in 0..3 {
                    for s in 0..3 {
                        sm[m][r][s] += f * proj[k][r][s];
                    }
                }
            }
            for p in 0..3 {
                rv[p] = add(rv[p], mul(res[k], w * c[p]));
            }
        }
        let pair = |p: usize, q: usize| {
            let (p, q) = (p.min(q), p.max(q));
            PAIRS.iter().position(|&x| x == (p, q)).unwrap_or(0)
        };

        // Unknown blocks: (coefficient index, component rows).
        let all = [0usize, 1, 2];
        let blocks: &[(usize, &[usize])] = match free {
            Free::All => &[(0, &fa), (1, &all), (2, &all)],
            Free::CentreAndV => &[(0, &fa), (2, &all)],
            Free::Centre => &[(0, &fa)],
        };
        let mut m = [[0f64; 8]; 8];
        let mut rhs = [0f64; 8];
        let mut oi = 0;
        for &(p, rows_p) in blocks {
            let mut oj = 0;
            for &(q, rows_q) in blocks {
                let s = &sm[pair(p, q)];
                for (r, &rp) in rows_p.iter().enumerate() {
                    for (c, &rq) in rows_q.iter().enumerate() {
                        m[oi + r][oj + c] = s[rp][rq];
                    }
                }
                oj += rows_q.len();
            }
            for (r, &rp) in rows_p.iter().enumerate() {
                rhs[oi + r] = -rv[p][rp];
            }
            oi += rows_p.len();
        }
        let n = oi;
        let ridge = 1e-6 * ts.n as f64;
        for (r, row) in m.iter_mut().enumerate().take(n) {
            row[r] += ridge;
        }
        let z = solve(&mut m, &mut rhs, n)?;

        let mut out = *self;
        let mut o = 0;
        for &(p, rows) in blocks {
            let target = match p {
                0 => &mut out.c,
                1 => &mut out.u,
                _ => &mut out.v,
            };
            for &r in rows {
                target[r] += z[o];
                o += 1;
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
    let mut ts = Targets {
        slot: [0; 16],
        t: [[0.0; 3]; 16],
        n: 0,
    };
    for (i, n) in ns.iter().enumerate() {
        if let Some(n) = n {
            ts.slot[ts.n] = i;
            ts.t[ts.n] = unit_target(*n);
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

    let mut best: Option<(NormalFit, Score)> = None;
    let mask = knob(&MASK, "MASK", 63);
    let iters = knob(&IT, "IT", 8);
    let pol = knob(&PQ, "PQ", 2);
    for (ii, init) in inits.into_iter().enumerate() {
        if mask & (1 << ii) == 0 { continue; }
        let Some(init) = init else { continue };
        let Some(mut lat) = init.normalized() else {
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
        // Plain and compensated quantisation, with one re-assignment pass.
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
    match best {
        Some((fit, _)) => fit,
        // Only reachable for degenerate input.
        None => assign_exact(encode_normal_f64(dir), 0, &ts).0,
    }
}

static MASK: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
static IT: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
static PQ: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
fn knob(c: &'static std::sync::OnceLock<usize>, name: &str, d: usize) -> usize {
    *c.get_or_init(|| std::env::var(name).ok().and_then(|x| x.parse().ok()).unwrap_or(d))
}
