//! Normal half of the block encoder (base normal, two 4-bit axes, 2+2-bit
//! indices per texel).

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

/// Encoded normal half of a block.
#[derive(Clone, Copy)]
pub(super) struct NormalFit {
    pub base: u32,
    pub axes: u32,
    pub uidx: u32,
    pub vidx: u32,
}

/// Quantises an axis (relative to a base with main component 1) with the
/// finest exponent that holds all three components in -8..7 after rounding
/// (exponent 15 with clamping if none does).
fn quantize_axis(x: V3) -> u32 {
    let mut e = 0u32;
    while e < 15 {
        let s = f64::from(1u32 << 13) / f64::from(1u32 << e);
        if x.iter().all(|&c| (-8.0..=7.0).contains(&(c * s).round())) {
            break;
        }
        e += 1;
    }
    let s = f64::from(1u32 << 13) / f64::from(1u32 << e);
    let q = x.map(|c| {
        let r = (c * s).round();
        // NaN maps to 0 through the `as` cast.
        r.clamp(-8.0, 7.0) as i32
    });
    e | (((q[2] as u32) & 15) << 4) | (((q[1] as u32) & 15) << 8) | (((q[0] as u32) & 15) << 12)
}

/// Score of a candidate: (worst dot product, sum of dot products); larger
/// is better, compared lexicographically.
#[derive(Clone, Copy, PartialEq, PartialOrd)]
struct Score(f64, f64);

/// Picks, for every used texel, the best of the 16 index pairs under the
/// exact decoder.
fn assign(base: u32, axes: u32, ts: &[(usize, V3)]) -> (NormalFit, Score) {
    let mut lat = [[0f64; 3]; 16];
    for (k, l) in lat.iter_mut().enumerate() {
        let n: Vec3 = lattice_normal(base, axes, (k & 3) as u32, (k >> 2) as u32);
        *l = [f64::from(n.x), f64::from(n.y), f64::from(n.z)];
    }
    let mut fit = NormalFit {
        base,
        axes,
        uidx: 0,
        vidx: 0,
    };
    let mut worst = f64::INFINITY;
    let mut sum = 0.0;
    for &(i, t) in ts {
        let mut best = 0;
        let mut best_d = f64::NEG_INFINITY;
        for (k, l) in lat.iter().enumerate() {
            let d = dot(*l, t);
            if d > best_d {
                best_d = d;
                best = k;
            }
        }
        fit.uidx |= ((best & 3) as u32) << (2 * i);
        fit.vidx |= ((best >> 2) as u32) << (2 * i);
        worst = worst.min(best_d);
        sum += best_d;
    }
    (fit, Score(worst, sum))
}

/// Nearest blend weight index for a projection coefficient.
fn nearest_weight(p: f64) -> usize {
    let mut best = 0;
    for k in 1..4 {
        if (W[k] - p).abs() < (W[best] - p).abs() {
            best = k;
        }
    }
    best
}

/// Given a centre `c` and axis `u`, returns the residual of the worst fitted
/// point (used as the second axis).
fn worst_residual(c: V3, u: V3, qs: &[V3]) -> V3 {
    let uu = dot(u, u);
    let mut v = [0.0; 3];
    let mut far = 0.0;
    for &q in qs {
        let d = sub(q, c);
        let r = if uu > 0.0 {
            sub(d, mul(u, W[nearest_weight(dot(d, u) / uu)]))
        } else {
            d
        };
        let rr = dot(r, r);
        if rr > far {
            far = rr;
            v = r;
        }
    }
    v
}

/// Dequantises a 16-bit axis field (inverse of [`quantize_axis`]).
fn dequantize_axis(half: u32) -> V3 {
    let s = f64::from(1u32 << (half & 15)) / f64::from(1u32 << 13);
    let q = |sh: u32| f64::from((((half >> sh) & 15) << 28) as i32 >> 28);
    [q(12) * s, q(8) * s, q(4) * s]
}

/// Continuous centre and axes, scaled so that the centre's main component
/// is ±1 (the scale the block format stores the axes in).
#[derive(Clone, Copy)]
struct Lattice {
    c: V3,
    u: V3,
    v: V3,
}

/// Which parameters a least-squares step may change.
#[derive(Clone, Copy, PartialEq)]
enum Free {
    /// The two non-main centre components and both axes (8 unknowns).
    All,
    /// The two non-main centre components and V (5 unknowns).
    CentreAndV,
    /// The two non-main centre components (2 unknowns).
    Centre,
}

impl Lattice {
    /// Rescales so that `|c[main]| = 1`; `None` if degenerate.
    fn normalized(self) -> Option<Lattice> {
        let m = self.c[main_axis(self.c)].abs();
        if !(m > 1e-12) || !m.is_finite() {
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

    /// Plain quantisation of all three parts.
    fn quantize(&self) -> (u32, u32) {
        (
            encode_normal_f64(self.c),
            quantize_axis(self.u) | (quantize_axis(self.v) << 16),
        )
    }

    /// Quantisation that compensates as it goes: quantise U, refit centre
    /// and V; quantise V, refit the centre; then encode the centre. Returns
    /// two candidates: one keeping the current V indices, one where V is
    /// re-seeded from the worst residual left after quantising U (so that V
    /// can cancel U's rounding error).
    fn quantize_compensated(&self, fit: &NormalFit, ts: &[(usize, V3)]) -> [(u32, u32); 2] {
        let uh = quantize_axis(self.u);
        let lat = Lattice {
            u: dequantize_axis(uh),
            ..*self
        };
        let finish = |lat: Lattice, fit: &NormalFit| {
            let mut lat = lat.refine(fit, ts, Free::CentreAndV).unwrap_or(lat);
            let vh = quantize_axis(lat.v);
            lat.v = dequantize_axis(vh);
            lat = lat.refine(fit, ts, Free::Centre).unwrap_or(lat);
            (encode_normal_f64(lat.c), uh | (vh << 16))
        };
        let first = finish(lat, fit);

        // Residuals (relative to the point length) of the U-only points.
        let mut worst = [0.0; 3];
        let mut far = -1.0;
        let mut res = [[0.0; 3]; 16];
        for &(i, t) in ts {
            let cu = W[((fit.uidx >> (2 * i)) & 3) as usize];
            let p = add(lat.c, mul(lat.u, cu));
            let r = sub(mul(t, dot(p, t).max(0.0)), p);
            res[i] = r;
            let e = dot(r, r) / dot(p, p).max(1e-24);
            if e > far {
                far = e;
                worst = r;
            }
        }
        let ww = dot(worst, worst);
        let mut fit2 = *fit;
        fit2.vidx = 0;
        if ww > 0.0 {
            for &(i, _) in ts {
                fit2.vidx |= (nearest_weight(dot(res[i], worst) / ww) as u32) << (2 * i);
            }
        }
        let second = finish(Lattice { v: worst, ..lat }, &fit2);
        [first, second]
    }

    /// One weighted least-squares step for a fixed index assignment,
    /// minimising the distance of each lattice point from its target ray
    /// (perpendicular distance, or the full distance if the point is behind
    /// the ray's origin), weighted by 1 / |point|^2 so that it approximates
    /// the squared angle error. The centre's main component stays ±1; a
    /// small ridge keeps the system regular.
    fn refine(&self, fit: &NormalFit, ts: &[(usize, V3)], free: Free) -> Option<Lattice> {
        const N: usize = 8;
        let a = main_axis(self.c);
        let e = |k: usize| {
            let mut x = [0.0; 3];
            x[k] = 1.0;
            x
        };
        let n = match free {
            Free::All => 8,
            Free::CentreAndV => 5,
            Free::Centre => 2,
        };
        let mut m = [[0f64; N]; N];
        let mut rhs = [0f64; N];
        for &(i, t) in ts {
            let cu = W[((fit.uidx >> (2 * i)) & 3) as usize];
            let cv = W[((fit.vidx >> (2 * i)) & 3) as usize];
            let l = self.point(cu, cv);
            let ll = dot(l, l);
            if !(ll > 1e-24) {
                continue;
            }
            let w = 1.0 / ll;
            let behind = dot(l, t) <= 0.0;
            let proj = |x: V3| if behind { x } else { sub(x, mul(t, dot(x, t))) };
            // Columns of the Jacobian of the point w.r.t. the unknowns.
            let mut cols = [[0f64; 3]; N];
            cols[0] = e((a + 1) % 3);
            cols[1] = e((a + 2) % 3);
            let mut k = 2;
            if free == Free::All {
                for d in 0..3 {
                    cols[k] = mul(e(d), cu);
                    k += 1;
                }
            }
            if free != Free::Centre {
                for d in 0..3 {
                    cols[k] = mul(e(d), cv);
                    k += 1;
                }
            }
            let pr = proj(l);
            let pc: [V3; N] = std::array::from_fn(|r| if r < n { proj(cols[r]) } else { [0.0; 3] });
            for r in 0..n {
                for s in r..n {
                    m[r][s] += w * dot(pc[r], pc[s]);
                }
                rhs[r] -= w * dot(pc[r], pr);
            }
        }
        let ridge = 1e-6 * ts.len() as f64;
        for r in 0..n {
            m[r][r] += ridge;
            for s in 0..r {
                m[r][s] = m[s][r];
            }
        }
        let z = solve(&mut m, &mut rhs, n)?;
        let mut out = *self;
        out.c[(a + 1) % 3] += z[0];
        out.c[(a + 2) % 3] += z[1];
        let mut k = 2;
        if free == Free::All {
            for d in 0..3 {
                out.u[d] += z[k + d];
            }
            k += 3;
        }
        if free != Free::Centre {
            for d in 0..3 {
                out.v[d] += z[k + d];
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

const ITERATIONS: usize = 6;

fn consider(best: &mut Option<(NormalFit, Score)>, fit: NormalFit, score: Score) {
    if best.as_ref().is_none_or(|(_, s)| score > *s) {
        *best = Some((fit, score));
    }
}

/// Encodes the normal half of a block.
pub(super) fn encode_normals(ns: &[Option<Vec3>; 16]) -> NormalFit {
    let mut ts: Vec<(usize, V3)> = Vec::with_capacity(16);
    for (i, n) in ns.iter().enumerate() {
        if let Some(n) = n {
            ts.push((i, unit_target(*n)));
        }
    }
    if ts.is_empty() {
        return NormalFit {
            base: NORMAL_PLUS_Z,
            axes: 0,
            uidx: 0,
            vidx: 0,
        };
    }

    // Base direction: mean, or the input nearest to it if the mean is short.
    let mut sum = [0.0; 3];
    for &(_, t) in &ts {
        sum = add(sum, t);
    }
    let sum_len = dot(sum, sum).sqrt();
    let dir = if sum_len >= 0.1 * ts.len() as f64 {
        mul(sum, 1.0 / sum_len)
    } else {
        let mut best = ts[0].1;
        for &(_, t) in &ts[1..] {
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
    let qs: Vec<V3> = ts
        .iter()
        .map(|&(_, t)| mul(t, b_len / dot(t, dir).max(0.5)))
        .collect();

    // Init A (reference style): U = farthest sample, V = worst residual.
    let init_a = {
        let mut u = [0.0; 3];
        let mut far = 0.0;
        for &q in &qs {
            let d = sub(q, b);
            if dot(d, d) > far {
                far = dot(d, d);
                u = d;
            }
        }
        Lattice {
            c: b,
            u,
            v: worst_residual(b, u, &qs),
        }
    };
    // Init B: centre and U from the farthest pair of samples.
    let init_b = {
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
        Lattice {
            c,
            u,
            v: worst_residual(c, u, &qs),
        }
    };

    let mut best: Option<(NormalFit, Score)> = None;
    for init in [init_a, init_b] {
        let Some(mut lat) = init.normalized() else {
            continue;
        };
        let (base, axes) = lat.quantize();
        let (mut fit, mut score) = assign(base, axes, &ts);
        consider(&mut best, fit, score);
        for _ in 0..ITERATIONS {
            match lat.refine(&fit, &ts, Free::All) {
                Some(l) => lat = l,
                None => break,
            }
            let mut round = None;
            for (base, axes) in lat.quantize_compensated(&fit, &ts) {
                let (f, s) = assign(base, axes, &ts);
                consider(&mut best, f, s);
                consider(&mut round, f, s);
            }
            let Some((f, s)) = round else { break };
            if s <= score {
                break;
            }
            fit = f;
            score = s;
        }
    }
    match best {
        Some((fit, _)) => fit,
        None => {
            // Only reachable for degenerate input; fall back to the base.
            let base = encode_normal_f64(dir);
            assign(base, 0, &ts).0
        }
    }
}
