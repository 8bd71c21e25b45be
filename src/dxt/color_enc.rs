//! Colour half of the block encoder (RGB565 endpoints + 2-bit indices).

use super::layout::{field, widen, RGB565_BITS as BITS, RGB565_SHIFT as SHIFT};
use super::{expand_565, palette_entry};

/// Expands a `bits`-wide channel value by bit replication.
fn expand(q: u32, bits: u32) -> i32 {
    widen(q, bits) as i32
}

/// The quantised value whose expansion is nearest to `x` (0..255; lower
/// value on ties).
fn quantize(x: i32, bits: u32) -> u32 {
    let max = (1i32 << bits) - 1;
    let x = x.clamp(0, 255);
    let guess = (x * max + 127) / 255;
    let mut best = 0u32;
    let mut best_err = i32::MAX;
    for q in (guess - 1).max(0)..=(guess + 1).min(max) {
        let err = (expand(q as u32, bits) - x).abs();
        if err < best_err {
            best_err = err;
            best = q as u32;
        }
    }
    best
}

fn pack(q: [u32; 3]) -> u32 {
    (q[0] << SHIFT[0]) | (q[1] << SHIFT[1]) | (q[2] << SHIFT[2])
}

fn unpack(c: u32) -> [u32; 3] {
    [0, 1, 2].map(|k| field(c, SHIFT[k], BITS[k]))
}

fn quantize_color(x: [i32; 3]) -> u32 {
    pack([
        quantize(x[0], BITS[0]),
        quantize(x[1], BITS[1]),
        quantize(x[2], BITS[2]),
    ])
}

/// Endpoints, index word and sum of squared errors of one candidate.
#[derive(Clone, Copy)]
struct Fit {
    c0: u32,
    c1: u32,
    idx: u32,
    sse: u32,
}

/// Assigns every used texel its nearest palette entry (squared RGB
/// distance, lowest index on ties).
fn evaluate(c0: u32, c1: u32, cols: &[Option<[u8; 3]>; 16]) -> Fit {
    let e0 = expand_565(c0);
    let e1 = expand_565(c1);
    let mut pal = [[0i32; 3]; 4];
    for (k, p) in pal.iter_mut().enumerate() {
        for ch in 0..3 {
            p[ch] = palette_entry(e0[ch], e1[ch], k as u32) as i32;
        }
    }
    let mut idx = 0u32;
    let mut sse = 0u32;
    for (i, c) in cols.iter().enumerate() {
        let Some(c) = c else { continue };
        let mut best = 0;
        let mut best_err = i32::MAX;
        for (k, p) in pal.iter().enumerate() {
            let mut e = 0;
            for ch in 0..3 {
                let d = p[ch] - i32::from(c[ch]);
                e += d * d;
            }
            if e < best_err {
                best_err = e;
                best = k as u32;
            }
        }
        idx |= best << (2 * i);
        sse += best_err as u32;
    }
    Fit { c0, c1, idx, sse }
}

/// Best endpoint pair for a block of one colour: per channel, the pair
/// (q0, q1) whose blend `(2*e0 + e1 + 1) / 3` is nearest to the target;
/// every texel uses index 2.
fn single_color(c: [u8; 3]) -> (u32, u32) {
    let mut q0s = [0u32; 3];
    let mut q1s = [0u32; 3];
    for ch in 0..3 {
        let bits = BITS[ch];
        let x = i32::from(c[ch]);
        let q = quantize(x, bits);
        let mut best = (q, q);
        let mut best_err = (expand(q, bits) - x).abs();
        for q0 in 0..(1u32 << bits) {
            let e0 = expand(q0, bits);
            let q1c = quantize(3 * x - 2 * e0, bits) as i32;
            let max = (1i32 << bits) - 1;
            for q1 in (q1c - 1).max(0)..=(q1c + 1).min(max) {
                let e1 = expand(q1 as u32, bits);
                let err = ((2 * e0 + e1 + 1) / 3 - x).abs();
                if err < best_err {
                    best_err = err;
                    best = (q0, q1 as u32);
                }
            }
        }
        q0s[ch] = best.0;
        q1s[ch] = best.1;
    }
    (pack(q0s), pack(q1s))
}

/// Least-squares endpoints for a fixed index assignment; `None` if the
/// system is singular (all texels share one blend weight).
fn least_squares(fit: &Fit, cols: &[Option<[u8; 3]>; 16]) -> Option<(u32, u32)> {
    const ALPHA: [f64; 4] = [1.0, 0.0, 2.0 / 3.0, 1.0 / 3.0];
    let (mut aa, mut ab, mut bb) = (0.0f64, 0.0f64, 0.0f64);
    let mut ax = [0.0f64; 3];
    let mut bx = [0.0f64; 3];
    for (i, c) in cols.iter().enumerate() {
        let Some(c) = c else { continue };
        let a = ALPHA[((fit.idx >> (2 * i)) & 3) as usize];
        let b = 1.0 - a;
        aa += a * a;
        ab += a * b;
        bb += b * b;
        for ch in 0..3 {
            ax[ch] += a * f64::from(c[ch]);
            bx[ch] += b * f64::from(c[ch]);
        }
    }
    let det = aa * bb - ab * ab;
    if det.abs() < 1e-9 {
        return None;
    }
    let mut e0 = [0i32; 3];
    let mut e1 = [0i32; 3];
    for ch in 0..3 {
        e0[ch] = ((bb * ax[ch] - ab * bx[ch]) / det)
            .round()
            .clamp(0.0, 255.0) as i32;
        e1[ch] = ((aa * bx[ch] - ab * ax[ch]) / det)
            .round()
            .clamp(0.0, 255.0) as i32;
    }
    Some((quantize_color(e0), quantize_color(e1)))
}

/// Encodes the colour half of a block: returns (endpoint word, index word).
pub(super) fn encode_colors(cols: &[Option<[u8; 3]>; 16]) -> (u32, u32) {
    let mut buf = [[0u8; 3]; 16];
    let mut n = 0;
    for c in cols.iter().flatten() {
        buf[n] = *c;
        n += 1;
    }
    let used = &buf[..n];
    let Some(&first) = used.first() else {
        return (0, 0);
    };
    if used.iter().all(|&c| c == first) {
        let (c0, c1) = single_color(first);
        return (c0 | (c1 << 16), 0xAAAA_AAAA);
    }

    // Two most distant colours.
    let mut pair = (0, 0);
    let mut far = -1i32;
    for i in 0..used.len() {
        for j in i + 1..used.len() {
            let mut d = 0;
            for ch in 0..3 {
                let x = i32::from(used[i][ch]) - i32::from(used[j][ch]);
                d += x * x;
            }
            if d > far {
                far = d;
                pair = (i, j);
            }
        }
    }
    let to_i32 = |c: [u8; 3]| c.map(i32::from);
    let mut best = evaluate(
        quantize_color(to_i32(used[pair.0])),
        quantize_color(to_i32(used[pair.1])),
        cols,
    );

    // Least-squares refinement of the endpoints.
    for _ in 0..4 {
        let Some((c0, c1)) = least_squares(&best, cols) else {
            break;
        };
        if (c0, c1) == (best.c0, best.c1) {
            break;
        }
        let f = evaluate(c0, c1, cols);
        if f.sse >= best.sse {
            break;
        }
        best = f;
    }

    // Hill-climb: +-1 on each quantised endpoint channel.
    for _ in 0..2 {
        let mut improved = false;
        for end in 0..2 {
            for ch in 0..3 {
                for step in [-1i32, 1] {
                    let mut q = [unpack(best.c0), unpack(best.c1)];
                    let nv = q[end][ch] as i32 + step;
                    if nv < 0 || nv >= (1 << BITS[ch]) {
                        continue;
                    }
                    q[end][ch] = nv as u32;
                    let f = evaluate(pack(q[0]), pack(q[1]), cols);
                    if f.sse < best.sse {
                        best = f;
                        improved = true;
                    }
                }
            }
        }
        if !improved {
            break;
        }
    }
    (best.c0 | (best.c1 << 16), best.idx)
}
