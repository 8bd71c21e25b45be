//! Normal half of the block encoder (base normal, two 4-bit axes, 2+2-bit
//! indices per texel).
//!
//! The decoded normal of a texel is the direction of `c + cu*U + cv*V`
//! (`c` = base with main component ±1, `cu`, `cv` in {-1, -1/3, 1/3, 1}),
//! a 4x4 parallelogram lattice of directions. The encoder fits that lattice
//! to the target directions by alternating index assignment and weighted
//! least squares (distance of each lattice point from its target ray,
//! weighted to approximate the squared angle), from two deterministic
//! starting lattices (the most divergent pair of targets; a square lattice
//! around the mean), then quantises with compensation (after rounding U the
//! centre and V are refitted, after rounding V the centre). Candidates (also
//! the base alone and the reference encoder's lattice) are scored with the
//! exact decoder; the one with the largest worst-case cosine wins (ties:
//! larger sum of cosines, then the earlier candidate).

use super::layout::{field, signed_field, AXIS_EXP_BITS, AXIS_Q_BITS, AXIS_Q_SHIFT};
use super::{encode_normal_f64, lattice_normals_soa, unit_target, NORMAL_PLUS_Z};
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
    let mask = (1 << AXIS_Q_BITS) - 1;
    (0..3).fold(e, |w, k| w | (((q[k] as u32) & mask) << AXIS_Q_SHIFT[k]))
}

/// Dequantises a 16-bit axis field (inverse of [`quantize_axis`]).
fn dequantize_axis(half: u32) -> V3 {
    let s = f64::from(1u32 << field(half, 0, AXIS_EXP_BITS)) / f64::from(1u32 << 13);
    AXIS_Q_SHIFT.map(|sh| f64::from(signed_field(half, sh, AXIS_Q_BITS)) * s)
}

/// Lattice directions in structure-of-arrays form (`f32` for a fast,
/// vectorisable search), indexed `iu + 4*iv`.
struct Points {
    x: [f32; 16],
    y: [f32; 16],
    z: [f32; 16],
}

/// Best of the 16 lattice directions for each target (lowest index on
/// ties, searched in `f32`); the score uses `f64` cosines of the chosen
/// directions.
fn assign_points(pts: &Points, ts: &Targets) -> (Indices, Score) {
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
        // Cosine in f64 with the f32 point re-normalised (its length error,
        // ~1e-7, would otherwise swamp the differences between tiny angles).
        let p = [
            f64::from(pts.x[b]),
            f64::from(pts.y[b]),
            f64::from(pts.z[b]),
        ];
        let pp = dot(p, p);
        let bd = if pp > 0.0 {
            dot(p, t) / pp.sqrt()
        } else {
            -1.0
        };
        idx.u |= (best[k] & 3) << (2 * slot);
        idx.v |= (best[k] >> 2) << (2 * slot);
        worst = worst.min(bd);
        sum += bd;
    }
    (idx, Score(worst, sum))
}

/// Index assignment and score under the exact decoder.
fn assign_exact(base: u32, axes: u32, ts: &Targets) -> (NormalFit, Score) {
    let [x, y, z] = lattice_normals_soa(base, axes);
    let pts = Points { x, y, z };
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
        let mut pts = Points {
            x: [0.0; 16],
            y: [0.0; 16],
            z: [0.0; 16],
        };
        for k in 0..16 {
            let p = self.point(W[k & 3], W[k >> 2]);
            [pts.x[k], pts.y[k], pts.z[k]] = p.map(|x| x as f32);
        }
        for k in 0..16 {
            let l2 = pts.x[k] * pts.x[k] + pts.y[k] * pts.y[k] + pts.z[k] * pts.z[k];
            let inv = if l2 > 0.0 { 1.0 / l2.sqrt() } else { 0.0 };
            pts.x[k] *= inv;
            pts.y[k] *= inv;
            pts.z[k] *= inv;
        }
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
            if !ll.is_finite() || ll <= 1e-24 {
                continue;
            }
            let d = dot(l, t);
            let inv_ll = 1.0 / ll;
            // Sample no closer to the origin than 1e-3 |l|.
            let s = if d > 0.0 && d * d >= 1e-6 * ll {
                d
            } else {
                1e-3 * ll.sqrt()
            };
            q[k] = mul(t, s);
            wgt[k] = inv_ll;
            err[k] = if d > 0.0 {
                (1.0 - d * d * inv_ll).max(0.0)
            } else {
                1.0
            };
            emax = emax.max(err[k]);
            coef[k] = [1.0, cu, cv];
        }
        let mut m = [[0.0; 3]; 3];
        let mut rhs = [[0.0; 3]; 3];
        let inv_emax = EMPHASIS / emax;
        for k in 0..ts.n {
            let w = wgt[k] * (1.0 + err[k] * inv_emax);
            let c = coef[k];
            for r in 0..3 {
                let wc = w * c[r];
                for s in r..3 {
                    m[r][s] += wc * c[s];
                }
                rhs[r] = add(rhs[r], mul(q[k], wc));
            }
        }
        m[1][0] = m[0][1];
        m[2][0] = m[0][2];
        m[2][1] = m[1][2];
        let free_coef = match free {
            Free::All => [true, true, true],
            Free::CentreAndV => [true, false, true],
            Free::Centre => [true, false, false],
        };
        let ridge = 1e-6 * ts.n as f64;
        let mut out = *self;
        for axis in 0..3 {
            let cur = [self.c[axis], self.u[axis], self.v[axis]];
            let is_free = |p: usize| free_coef[p] && !(p == 0 && axis == a);
            let mut unknown = [0usize; 3];
            let mut n = 0;
            for p in 0..3 {
                if is_free(p) {
                    unknown[n] = p;
                    n += 1;
                }
            }
            if n == 0 {
                continue;
            }
            let mut sm = [[0.0; 3]; 3];
            let mut sr = [0.0; 3];
            for r in 0..n {
                let p = unknown[r];
                sr[r] = rhs[p][axis] + ridge * cur[p];
                for (f, &cf) in cur.iter().enumerate() {
                    if !is_free(f) {
                        sr[r] -= m[p][f] * cf;
                    }
                }
                for s in 0..n {
                    sm[r][s] = m[p][unknown[s]];
                }
                sm[r][r] += ridge;
            }
            let z = solve_small(sm, sr, n)?;
            for r in 0..n {
                match unknown[r] {
                    0 => out.c[axis] = z[r],
                    1 => out.u[axis] = z[r],
                    _ => out.v[axis] = z[r],
                }
            }
        }
        out.normalized()
    }
}

/// Solves the leading `n` x `n` (n = 1..3) system by Cramer's rule; `None`
/// if singular or not finite.
fn solve_small(m: [[f64; 3]; 3], b: [f64; 3], n: usize) -> Option<[f64; 3]> {
    let z = match n {
        1 => [b[0] / m[0][0], 0.0, 0.0],
        2 => {
            let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
            [
                (b[0] * m[1][1] - m[0][1] * b[1]) / det,
                (m[0][0] * b[1] - b[0] * m[1][0]) / det,
                0.0,
            ]
        }
        _ => {
            let det3 = |c0: V3, c1: V3, c2: V3| dot(c0, cross(c1, c2));
            let col = |k: usize| [m[0][k], m[1][k], m[2][k]];
            let det = det3(col(0), col(1), col(2));
            [
                det3(b, col(1), col(2)) / det,
                det3(col(0), b, col(2)) / det,
                det3(col(0), col(1), b) / det,
            ]
        }
    };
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

/// Like [`worst_residual`] but against the target rays: for each target
/// the best point `c + w*U` is taken, and the residual (perpendicular to the
/// ray) that is largest relative to the point's length is returned.
fn worst_ray_residual(c: V3, u: V3, ts: &Targets) -> V3 {
    let mut v = [0.0; 3];
    let mut far = 0.0;
    for (_, t) in ts.iter() {
        let mut best: Option<(f64, V3)> = None;
        for w in W {
            let p = add(c, mul(u, w));
            let Some(pn) = normalize(p) else { continue };
            let cos = dot(pn, t);
            if best.is_none_or(|(b, _)| cos > b) {
                best = Some((cos, p));
            }
        }
        let Some((_, p)) = best else { continue };
        let r = sub(mul(t, dot(p, t).max(0.0)), p);
        let e = dot(r, r) / dot(p, p);
        if e > far {
            far = e;
            v = r;
        }
    }
    v
}

/// Maximum number of continuous refinement steps per starting lattice.
const ITERATIONS: usize = 4;

/// Worst-case cosine above which the base alone is accepted (2e-4 rad).
const GOOD_ENOUGH_COS: f64 = 1.0 - 2e-8;

/// Encodes the normal half of a block.
pub(super) fn encode_normals(ns: &[Option<Vec3>; 16]) -> NormalFit {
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

    // Safety net and early exit: the base alone (enough for identical
    // normals).
    let (f, s) = assign_exact(encode_normal_f64(dir), 0, &ts);
    if s.0 >= GOOD_ENOUGH_COS {
        return f;
    }
    let mut best = (f, s);

    // The reference encoder's lattice (base = mean, U = farthest sample
    // from the base, V = the worst residual), quantised as is, so the
    // result is never worse than this reference-style encoding.
    let mut u = [0.0; 3];
    let mut far = 0.0;
    for &q in qs {
        let d = sub(q, b);
        if dot(d, d) > far {
            far = dot(d, d);
            u = d;
        }
    }
    let v = worst_residual(b, u, qs);
    let axes = quantize_axis(u) | (quantize_axis(v) << 16);
    let (f, s) = assign_exact(encode_normal_f64(b), axes, &ts);
    if s > best.1 {
        best = (f, s);
    }

    // Starting lattices for the refinement. Mean of the samples:
    let centre = mul(
        qs.iter().fold([0.0; 3], |s, &q| add(s, q)),
        1.0 / ts.n as f64,
    );

    // Centre and U from the most divergent pair of targets (ideal for two
    // clusters, e.g. at an edge), V = the worst residual. For pairs more
    // than 90 degrees apart the second ray is sampled farther out (up to
    // 3x for opposite normals) so that the centre does not collapse
    // towards the origin, which would leave U huge and coarsely quantised.
    let mut pair = (0, 0);
    let mut cos_min = 2.0;
    for i in 0..ts.n {
        for j in i + 1..ts.n {
            let d = dot(targets[i], targets[j]);
            if d < cos_min {
                cos_min = d;
                pair = (i, j);
            }
        }
    }
    let pj = targets[pair.0];
    let pk = mul(targets[pair.1], 1.0 + 2.0 * (-cos_min).max(0.0));
    let c = mul(add(pj, pk), 0.5);
    let u = mul(sub(pk, pj), 0.5);
    let farthest_pair = Lattice {
        c,
        u,
        v: worst_ray_residual(c, u, &ts),
    };

    // A box lattice along the principal axes of the samples (in the plane
    // perpendicular to the mean direction), each axis spanning the extreme
    // sample.
    let (t1, t2) = {
        let h = if dir[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let t1 = normalize(cross(dir, h)).unwrap_or([0.0; 3]);
        (t1, cross(dir, t1))
    };
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for &q in qs {
        let d = sub(q, centre);
        let (x, y) = (dot(d, t1), dot(d, t2));
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
    }
    // Principal direction of the 2x2 covariance, computed algebraically
    // (no libm transcendentals, so the result is the same on every
    // platform): eigenvector of the larger eigenvalue.
    let half = 0.5 * (sxx - syy);
    let lambda = 0.5 * (sxx + syy) + (half * half + sxy * sxy).sqrt();
    let (ex, ey) = if sxx >= syy {
        (lambda - syy, sxy)
    } else {
        (sxy, lambda - sxx)
    };
    let el = (ex * ex + ey * ey).sqrt();
    let (ca, sa) = if el > 0.0 {
        (ex / el, ey / el)
    } else {
        (1.0, 0.0)
    };
    let e1 = add(mul(t1, ca), mul(t2, sa));
    let e2 = add(mul(t1, -sa), mul(t2, ca));
    let (mut m1, mut m2) = (0.0f64, 0.0f64);
    for &q in qs {
        let d = sub(q, centre);
        m1 = m1.max(dot(d, e1).abs());
        m2 = m2.max(dot(d, e2).abs());
    }
    let pca_box = Lattice {
        c: centre,
        u: mul(e1, m1),
        v: mul(e2, m2),
    };

    for init in [farthest_pair, pca_box] {
        let Some(mut lat) = init.normalized() else {
            continue;
        };
        // Continuous refinement.
        let (mut idx, mut score) = lat.assign(&ts);
        let (mut cur, mut cur_idx) = (lat, idx);
        for _ in 0..ITERATIONS {
            let Some(l) = cur.refine(cur_idx, &ts, Free::All) else {
                break;
            };
            let (i, s) = l.assign(&ts);
            let same = i.u == cur_idx.u && i.v == cur_idx.v;
            (cur, cur_idx) = (l, i);
            if s > score {
                (lat, idx, score) = (l, i, s);
            }
            if same {
                break;
            }
        }
        // Plain and compensated quantisation, scored with the exact decoder.
        let axes = quantize_axis(lat.u) | (quantize_axis(lat.v) << 16);
        let mut cands = [(encode_normal_f64(lat.c), axes); 3];
        cands[1..].copy_from_slice(&lat.quantize_compensated(idx, &ts));
        for (base, axes) in cands {
            let (f, s) = assign_exact(base, axes, &ts);
            if s > best.1 {
                best = (f, s);
            }
        }
    }
    best.0
}
