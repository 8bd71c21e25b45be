//! Textures: decoded images with a mip chain of averages and of per-channel minima and maxima.
//!
//! Storage is RGBA8. Colour textures keep their RGB channels sRGB-encoded (alpha is always
//! linear); every filtering operation decodes texels to linear first, and mip averages are
//! computed in linear space (in `f32`, from the unquantised previous level) and re-encoded to the
//! nearest byte. Because the sRGB transfer function is monotonic, the min/max mips are exact in
//! either encoding, and a level's average always lies inside its own min/max.
//!
//! Mip level `k + 1` has size `ceil(w_k / 2) x ceil(h_k / 2)`; its texel `(i, j)` reduces the
//! (up to) 2x2 texels `(2i..2i+1, 2j..2j+1)` of level `k` that exist, so on non-power-of-two
//! sizes the last row/column averages fewer texels. By induction, texel `i` of level `L` covers
//! exactly the level-0 texels `[i * 2^L, (i + 1) * 2^L)` (clipped to the image), which is what
//! makes [`Texture::sample_range`] conservative. Sampling scales UVs by each level's own size, as
//! GPUs do, which misaligns odd-sized levels by up to half a texel.

use glam::{DVec2, Vec2, Vec4};
use rayon::prelude::*;
use std::fmt;
use std::path::Path;

use super::util::read_file;
use super::MeshError;

/// Texture coordinate wrap mode (glTF sampler semantics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Wrap {
    #[default]
    Repeat,
    MirroredRepeat,
    ClampToEdge,
}

impl Wrap {
    /// Maps texel index `i` into `0..n` (`n >= 1`).
    pub(super) fn apply(self, i: i64, n: i64) -> i64 {
        match self {
            Wrap::Repeat => i.rem_euclid(n),
            Wrap::MirroredRepeat => {
                let t = i.rem_euclid(2 * n);
                if t < n {
                    t
                } else {
                    2 * n - 1 - t
                }
            }
            Wrap::ClampToEdge => i.clamp(0, n - 1),
        }
    }
}

#[derive(Clone)]
struct Level {
    w: u32,
    h: u32,
    avg: Vec<[u8; 4]>,
    /// Empty on level 0, where min = max = avg.
    min: Vec<[u8; 4]>,
    max: Vec<[u8; 4]>,
}

impl Level {
    fn min_texels(&self) -> &[[u8; 4]] {
        if self.min.is_empty() {
            &self.avg
        } else {
            &self.min
        }
    }
    fn max_texels(&self) -> &[[u8; 4]] {
        if self.max.is_empty() {
            &self.avg
        } else {
            &self.max
        }
    }
}

/// A texture with its mip chains. Construct with [`Texture::load`] or [`Texture::from_rgba8`].
#[derive(Clone)]
pub struct Texture {
    pub width: u32,
    pub height: u32,
    pub wrap_s: Wrap,
    pub wrap_t: Wrap,
    /// Where the texels came from (file path, glTF image name), for messages.
    pub source: String,
    srgb: bool,
    levels: Vec<Level>,
}

impl fmt::Debug for Texture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Texture")
            .field("source", &self.source)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("wrap_s", &self.wrap_s)
            .field("wrap_t", &self.wrap_t)
            .field("srgb", &self.srgb)
            .field("levels", &self.levels.len())
            .finish()
    }
}

/// A stored texel in linear RGBA: RGB through [`crate::srgb::decode_table`] when `srgb`, alpha
/// (and RGB otherwise) as byte / 255.
fn decode_texel(t: [u8; 4], srgb: bool) -> Vec4 {
    if srgb {
        let lut = crate::srgb::decode_table();
        Vec4::new(
            lut[t[0] as usize],
            lut[t[1] as usize],
            lut[t[2] as usize],
            t[3] as f32 / 255.0,
        )
    } else {
        Vec4::new(t[0] as f32, t[1] as f32, t[2] as f32, t[3] as f32) / 255.0
    }
}

fn encode_linear(v: f32) -> u8 {
    (v * 255.0).round().clamp(0.0, 255.0) as u8
}

fn min4(a: [u8; 4], b: [u8; 4]) -> [u8; 4] {
    [
        a[0].min(b[0]),
        a[1].min(b[1]),
        a[2].min(b[2]),
        a[3].min(b[3]),
    ]
}

fn max4(a: [u8; 4], b: [u8; 4]) -> [u8; 4] {
    [
        a[0].max(b[0]),
        a[1].max(b[1]),
        a[2].max(b[2]),
        a[3].max(b[3]),
    ]
}

/// What a decoded image is used for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum TexKind {
    /// sRGB colour plus linear alpha.
    Color,
    /// Coverage only (OBJ `map_d`): white RGB, alpha = the image's alpha channel when it has a
    /// non-opaque one, otherwise its (unlinearised) luminance.
    Alpha,
    /// A height map (OBJ `disp`, `bump`): the image's luminance, linear, in RGB; opaque.
    Height,
}

impl Texture {
    /// Builds a texture from tightly packed RGBA8 rows, top row first. With `srgb`, the RGB
    /// channels are sRGB-encoded (alpha is always linear). `None` when the size is zero or does
    /// not match the data.
    pub fn from_rgba8(
        width: u32,
        height: u32,
        rgba: &[u8],
        srgb: bool,
        wrap_s: Wrap,
        wrap_t: Wrap,
    ) -> Option<Texture> {
        if width == 0 || height == 0 {
            return None;
        }
        let n = (width as usize).checked_mul(height as usize)?;
        if rgba.len() != n.checked_mul(4)? {
            return None;
        }
        let texels = rgba
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect();
        Some(Self::from_texels(
            width,
            height,
            texels,
            srgb,
            wrap_s,
            wrap_t,
            String::new(),
        ))
    }

    /// Loads an image file as an sRGB colour texture with [`Wrap::Repeat`].
    pub fn load(path: &Path) -> Result<Texture, MeshError> {
        Self::load_kind(path, TexKind::Color)
    }

    /// Loads an image file as a height map (its luminance, linear 0..1, in every colour
    /// channel) with [`Wrap::Repeat`].
    pub fn load_height(path: &Path) -> Result<Texture, MeshError> {
        Self::load_kind(path, TexKind::Height)
    }

    fn load_kind(path: &Path, kind: TexKind) -> Result<Texture, MeshError> {
        let bytes = read_file(path)?;
        let name = path.display().to_string();
        decode_texture(&bytes, &name, kind, Wrap::Repeat, Wrap::Repeat).map_err(|m| {
            MeshError::Texture {
                file: path.to_path_buf(),
                element: "image".into(),
                name: name.clone(),
                message: m,
            }
        })
    }

    fn from_texels(
        width: u32,
        height: u32,
        texels: Vec<[u8; 4]>,
        srgb: bool,
        wrap_s: Wrap,
        wrap_t: Wrap,
        source: String,
    ) -> Texture {
        let levels = build_levels(width, height, texels, srgb);
        Texture {
            width,
            height,
            wrap_s,
            wrap_t,
            source,
            srgb,
            levels,
        }
    }

    /// Whether RGB is stored sRGB-encoded (colour textures) or linear.
    pub fn is_srgb(&self) -> bool {
        self.srgb
    }

    /// The full image (level 0) as tightly packed RGBA8 rows, top row first: what
    /// [`Texture::from_rgba8`] takes back (with [`Texture::is_srgb`] and the wrap modes) to make
    /// the same texture, mip chains included.
    pub fn rgba8(&self) -> Vec<u8> {
        self.levels[0].avg.iter().flatten().copied().collect()
    }

    /// Number of mip levels (level 0 is the full image, the last one is 1x1).
    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Size of mip level `level` (clamped to the last level).
    pub fn level_size(&self, level: usize) -> (u32, u32) {
        let l = &self.levels[level.min(self.levels.len() - 1)];
        (l.w, l.h)
    }

    /// Linear average, minimum and maximum of texel `(x, y)` of `level` (all clamped in range).
    pub fn texel(&self, level: usize, x: u32, y: u32) -> (Vec4, Vec4, Vec4) {
        let l = &self.levels[level.min(self.levels.len() - 1)];
        let i = (y.min(l.h - 1) as usize) * l.w as usize + x.min(l.w - 1) as usize;
        (
            self.decode(l.avg[i]),
            self.decode(l.min_texels()[i]),
            self.decode(l.max_texels()[i]),
        )
    }

    fn decode(&self, t: [u8; 4]) -> Vec4 {
        decode_texel(t, self.srgb)
    }

    /// Trilinear sample in linear RGBA. `footprint` is the UV-space extent of the sampled area;
    /// the mip level is `log2(footprint * max(width, height))`. Non-finite UVs sample `(0, 0)`.
    pub fn sample(&self, uv: Vec2, footprint: f32) -> Vec4 {
        let uv = if uv.is_finite() { uv } else { Vec2::ZERO };
        let last = self.levels.len() - 1;
        let texels = footprint * self.width.max(self.height) as f32;
        let lod = if texels.is_finite() && texels > 1.0 {
            texels.log2().min(last as f32)
        } else {
            0.0
        };
        let l0 = lod.floor() as usize;
        let t = lod - l0 as f32;
        let a = self.bilinear(l0, uv);
        if t > 0.0 && l0 < last {
            a.lerp(self.bilinear(l0 + 1, uv), t)
        } else {
            a
        }
    }

    fn bilinear(&self, level: usize, uv: Vec2) -> Vec4 {
        let l = &self.levels[level];
        let (w, h) = (l.w as i64, l.h as i64);
        let x = uv.x as f64 * l.w as f64 - 0.5;
        let y = uv.y as f64 * l.h as f64 - 0.5;
        let (xf, yf) = (x.floor(), y.floor());
        let (fx, fy) = ((x - xf) as f32, (y - yf) as f32);
        let (x0, y0) = (xf as i64, yf as i64);
        let xs = [
            self.wrap_s.apply(x0, w),
            self.wrap_s.apply(x0.saturating_add(1), w),
        ];
        let ys = [
            self.wrap_t.apply(y0, h),
            self.wrap_t.apply(y0.saturating_add(1), h),
        ];
        let at = |xi: i64, yi: i64| self.decode(l.avg[(yi * w + xi) as usize]);
        let top = at(xs[0], ys[0]).lerp(at(xs[1], ys[0]), fx);
        let bottom = at(xs[0], ys[1]).lerp(at(xs[1], ys[1]), fx);
        top.lerp(bottom, fy)
    }

    /// Conservative linear `(min, max)` per channel over the UV rectangle `uv_min..uv_max`
    /// (corners in any order), wrap modes applied. The range contains every level-0 texel that
    /// bilinear filtering touches for a point inside the rectangle, hence every
    /// `sample(uv, footprint)` with `uv` inside and a footprint under one texel. To bound samples
    /// with a larger footprint, pad the rectangle by the footprint. Non-finite input gives the
    /// range of the whole texture.
    pub fn sample_range(&self, uv_min: Vec2, uv_max: Vec2) -> (Vec4, Vec4) {
        let top = &self.levels[self.levels.len() - 1];
        if !(uv_min.is_finite() && uv_max.is_finite()) {
            return (
                self.decode(top.min_texels()[0]),
                self.decode(top.max_texels()[0]),
            );
        }
        let lo = uv_min.min(uv_max);
        let hi = uv_min.max(uv_max);
        let xs = axis_intervals(lo.x, hi.x, self.width, self.wrap_s);
        let ys = axis_intervals(lo.y, hi.y, self.height, self.wrap_t);
        let mut mn = [255u8; 4];
        let mut mx = [0u8; 4];
        for &(xa, xb) in xs.iter().flatten() {
            for &(ya, yb) in ys.iter().flatten() {
                let (a, b) = self.block_range(xa, xb, ya, yb);
                mn = min4(mn, a);
                mx = max4(mx, b);
            }
        }
        (self.decode(mn), self.decode(mx))
    }

    /// Conservative linear `(min, max)` per channel of the texture's values over the UV
    /// rectangle `uv_min..uv_max` (corners in any order): of `sample(uv, 0.0)`, the bilinear
    /// reconstruction of the image that a magnified surface shows, for every `uv` inside. A
    /// rectangle of at most [`RANGE_CELLS`] texels per side is exact: bilinear interpolation is
    /// linear along each axis, so on the part of the rectangle between four texel centres its
    /// extremes are at that part's corners. A larger one reads the min/max mips
    /// ([`Texture::sample_range`]: every texel that bilinear filtering touches), which the
    /// texture's averages over any part of it ([`Texture::box_filter`]) lie inside too.
    /// Non-finite input gives the range of the whole texture.
    pub fn bilinear_range(&self, uv_min: DVec2, uv_max: DVec2) -> (Vec4, Vec4) {
        if !(uv_min.is_finite() && uv_max.is_finite()) {
            return self.sample_range(Vec2::NAN, Vec2::NAN);
        }
        let size = DVec2::new(self.width as f64, self.height as f64);
        // Texel centres at integers.
        let lo = uv_min.min(uv_max) * size - 0.5;
        let hi = uv_min.max(uv_max) * size - 0.5;
        if (hi - lo).max_element() > RANGE_CELLS {
            return self.sample_range(uv_min.min(uv_max).as_vec2(), uv_min.max(uv_max).as_vec2());
        }
        let (mut mn, mut mx) = (Vec4::INFINITY, Vec4::NEG_INFINITY);
        for j in lo.y.floor() as i64..=hi.y.floor() as i64 {
            for i in lo.x.floor() as i64..=hi.x.floor() as i64 {
                let [t00, t10, t01, t11] = self.cell_texels(0, i, j);
                let (x0, x1) = (
                    lo.x.max(i as f64) - i as f64,
                    hi.x.min(i as f64 + 1.0) - i as f64,
                );
                let (y0, y1) = (
                    lo.y.max(j as f64) - j as f64,
                    hi.y.min(j as f64 + 1.0) - j as f64,
                );
                for (x, y) in [(x0, y0), (x1, y0), (x0, y1), (x1, y1)] {
                    let (x, y) = (x as f32, y as f32);
                    let v = t00.lerp(t10, x).lerp(t01.lerp(t11, x), y);
                    mn = mn.min(v);
                    mx = mx.max(v);
                }
            }
        }
        (mn, mx)
    }

    /// The four texels of `level` around the cell between texel centres `(i, j)` and
    /// `(i + 1, j + 1)` (indices of that level, unwrapped): `[(i, j), (i + 1, j), (i, j + 1),
    /// (i + 1, j + 1)]`, linear. Wrap modes apply to the level-0 texel at each one's centre
    /// (on non-power-of-two sizes a coarse level's wrapped texel is the one holding it).
    fn cell_texels(&self, level: usize, i: i64, j: i64) -> [Vec4; 4] {
        let l = &self.levels[level];
        let half = (1i64 << level) / 2;
        let unwrapped = |c: i64| c.wrapping_shl(level as u32).wrapping_add(half);
        let x = |c: i64| {
            (self.wrap_s.apply(unwrapped(c), self.width as i64) >> level).min(l.w as i64 - 1)
        };
        let y = |c: i64| {
            (self.wrap_t.apply(unwrapped(c), self.height as i64) >> level).min(l.h as i64 - 1)
        };
        let (x0, x1, y0, y1) = (x(i), x(i.wrapping_add(1)), y(j), y(j.wrapping_add(1)));
        let at = |x: i64, y: i64| self.decode(l.avg[(y * l.w as i64 + x) as usize]);
        [at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1)]
    }

    /// The box filter of the texture over the convex UV polygon `poly`: the area-weighted
    /// average in linear RGBA of the texture's bilinear reconstruction (what `sample(uv, 0.0)`
    /// gives) over the polygon, on the finest mip level on which the polygon spans at most
    /// [`BOX_CELLS`] texels (a coarser level's reconstruction is that of the level's averages).
    /// Exact per cell between four texel centres: the bilinear function's integral over the
    /// polygon's part in the cell, from the part's area, first moments and `xy` moment. A
    /// polygon without area (a point, a line) gives the value at its mean point; one that
    /// repeats the whole texture many times over gives the texture's average. Non-finite
    /// coordinates read texel `(0, 0)`.
    pub fn box_filter(&self, poly: &[DVec2]) -> Vec4 {
        let size = DVec2::new(self.width as f64, self.height as f64);
        let n = poly.len().min(POLY_MAX);
        if n == 0 || poly[..n].iter().any(|p| !p.is_finite()) {
            return self.decode(self.levels[0].avg[0]);
        }
        let (lo, hi) = poly[..n].iter().fold(
            (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY)),
            |(lo, hi), p| (lo.min(*p * size), hi.max(*p * size)),
        );
        let extent = (hi - lo).max_element();
        let last = self.levels.len() - 1;
        let mut level = 0;
        while level < last && extent > BOX_CELLS * (1u64 << level) as f64 {
            level += 1;
        }
        let scale = 1.0 / (1u64 << level) as f64;
        if extent * scale > 4.0 * BOX_CELLS {
            // Many repeats of the whole texture (the last level is one texel): its average.
            return self.decode(self.levels[last].avg[0]);
        }
        // The polygon in the level's texel units, texel centres at integers.
        let mut pts = [DVec2::ZERO; POLY_MAX];
        for (q, p) in pts.iter_mut().zip(poly) {
            *q = *p * size * scale - 0.5;
        }
        let pts = &pts[..n];
        let (clo, chi) = (lo * scale - 0.5, hi * scale - 0.5);
        let (x0, x1) = (clo.x.floor() as i64, chi.x.floor() as i64);
        let (y0, y1) = (clo.y.floor() as i64, chi.y.floor() as i64);
        let mut sum = Vec4::ZERO;
        let mut total = 0.0;
        let mut integrate = |part: &[DVec2], i: i64, j: i64| {
            let o = DVec2::new(i as f64, j as f64);
            let m = moments(part, o);
            if m[0] == 0.0 {
                return;
            }
            let [t00, t10, t01, t11] = self.cell_texels(level, i, j);
            let [a, sx, sy, sxy] = m.map(|v| v as f32);
            sum += t00 * a + (t10 - t00) * sx + (t01 - t00) * sy + (t00 - t10 - t01 + t11) * sxy;
            total += m[0];
        };
        if x0 == x1 && y0 == y1 {
            integrate(pts, x0, y0);
        } else {
            for j in y0..=y1 {
                let row = clip_poly(pts, 1, j as f64, 1.0);
                let row = clip_poly(&row.0[..row.1], 1, j as f64 + 1.0, -1.0);
                if row.1 < 3 {
                    continue;
                }
                for i in x0..=x1 {
                    let p = clip_poly(&row.0[..row.1], 0, i as f64, 1.0);
                    let p = clip_poly(&p.0[..p.1], 0, i as f64 + 1.0, -1.0);
                    if p.1 >= 3 {
                        integrate(&p.0[..p.1], i, j);
                    }
                }
            }
        }
        if total.abs() > 1e-12 * (extent * scale).max(1.0) {
            sum / total as f32
        } else {
            let mean = pts.iter().copied().sum::<DVec2>() / n as f64;
            let (i, j) = (mean.x.floor(), mean.y.floor());
            let [t00, t10, t01, t11] = self.cell_texels(level, i as i64, j as i64);
            let (fx, fy) = ((mean.x - i) as f32, (mean.y - j) as f32);
            t00.lerp(t10, fx).lerp(t01.lerp(t11, fx), fy)
        }
    }

    /// Min/max over level-0 texels `[xa, xb] x [ya, yb]` (inclusive, in range), read from the
    /// coarsest mip where the rectangle spans at most 4x4 texels.
    fn block_range(&self, xa: u32, xb: u32, ya: u32, yb: u32) -> ([u8; 4], [u8; 4]) {
        let last = self.levels.len() - 1;
        let mut level = 0;
        while level < last
            && ((xb >> level) - (xa >> level) > 3 || (yb >> level) - (ya >> level) > 3)
        {
            level += 1;
        }
        let l = &self.levels[level];
        let (mins, maxs) = (l.min_texels(), l.max_texels());
        let mut mn = [255u8; 4];
        let mut mx = [0u8; 4];
        let (x1, y1) = ((xb >> level).min(l.w - 1), (yb >> level).min(l.h - 1));
        for y in (ya >> level)..=y1 {
            for x in (xa >> level)..=x1 {
                let i = y as usize * l.w as usize + x as usize;
                mn = min4(mn, mins[i]);
                mx = max4(mx, maxs[i]);
            }
        }
        (mn, mx)
    }
}

/// The level-0 texel index intervals (at most two) that bilinear filtering touches for
/// coordinates in `[lo, hi]` on an axis of `n` texels.
fn axis_intervals(lo: f32, hi: f32, n: u32, wrap: Wrap) -> [Option<(u32, u32)>; 2] {
    let nf = n as f64;
    let a = (lo as f64 * nf - 0.5).floor();
    let b = (hi as f64 * nf - 0.5).floor() + 1.0;
    wrap_interval(a, b, n, wrap)
}

/// The texel intervals (at most two, in `0..n`) that the unwrapped texel indices `a..=b`
/// (integers as `f64`) map to under `wrap`.
fn wrap_interval(a: f64, b: f64, n: u32, wrap: Wrap) -> [Option<(u32, u32)>; 2] {
    let nf = n as f64;
    let full = [Some((0, n - 1)), None];
    let n = n as i64;
    let (ai, bi) = (a as i64, b as i64);
    match wrap {
        Wrap::ClampToEdge => [
            Some((ai.clamp(0, n - 1) as u32, bi.clamp(0, n - 1) as u32)),
            None,
        ],
        _ if b - a + 1.0 >= nf || bi - ai + 1 >= n => full,
        Wrap::Repeat => {
            let s = ai.rem_euclid(n);
            let e = s + (bi - ai);
            if e < n {
                [Some((s as u32, e as u32)), None]
            } else {
                [Some((s as u32, n as u32 - 1)), Some((0, (e - n) as u32))]
            }
        }
        Wrap::MirroredRepeat => {
            let (ma, mb) = (wrap.apply(ai, n), wrap.apply(bi, n));
            let (lo, hi) = (ma.min(mb) as u32, ma.max(mb) as u32);
            if ai.div_euclid(n) == bi.div_euclid(n) {
                [Some((lo, hi)), None]
            } else if ai.div_euclid(n).rem_euclid(2) == 0 {
                // Forward then backward: folds at the top.
                [Some((lo, n as u32 - 1)), None]
            } else {
                [Some((0, hi)), None]
            }
        }
    }
}

/// [`Texture::bilinear_range`] is exact for rectangles of at most this many texels per side.
pub const RANGE_CELLS: f64 = 4.0;

/// [`Texture::box_filter`] reads the finest mip level on which the polygon's UV extent is at
/// most this many texels.
pub const BOX_CELLS: f64 = 4.0;

/// Most vertices of a polygon that [`Texture::box_filter`] takes (a triangle clipped to a cube
/// has at most 9), plus the four a texel's cell may add.
const POLY_MAX: usize = 16;

/// The part of the convex polygon `p` with `sign * (v[axis] - at) >= 0` (Sutherland-Hodgman).
fn clip_poly(p: &[DVec2], axis: usize, at: f64, sign: f64) -> ([DVec2; POLY_MAX], usize) {
    let mut out = [DVec2::ZERO; POLY_MAX];
    let mut n = 0;
    let mut push = |v: DVec2| {
        if n < POLY_MAX {
            out[n] = v;
            n += 1;
        }
    };
    for i in 0..p.len() {
        let (a, b) = (p[i], p[(i + 1) % p.len()]);
        let (da, db) = (sign * (a[axis] - at), sign * (b[axis] - at));
        if da >= 0.0 {
            push(a);
        }
        if (da >= 0.0) != (db >= 0.0) {
            let mut v = a + (b - a) * (da / (da - db));
            v[axis] = at;
            push(v);
        }
    }
    (out, n)
}

/// Signed area and the moments `∫x`, `∫y`, `∫xy` of the polygon `p`, in coordinates
/// relative to `o` (Green's theorem over the edges; positive counter-clockwise).
fn moments(p: &[DVec2], o: DVec2) -> [f64; 4] {
    let mut m = [0.0; 4];
    for i in 0..p.len() {
        let (a, b) = (p[i] - o, p[(i + 1) % p.len()] - o);
        let c = a.perp_dot(b);
        m[0] += c;
        m[1] += (a.x + b.x) * c;
        m[2] += (a.y + b.y) * c;
        m[3] += (a.x * b.y + 2.0 * a.x * a.y + 2.0 * b.x * b.y + b.x * a.y) * c;
    }
    [m[0] / 2.0, m[1] / 6.0, m[2] / 6.0, m[3] / 24.0]
}

type Row = (Vec<[u8; 4]>, Vec<[u8; 4]>, Vec<[u8; 4]>, Vec<Vec4>);

fn build_levels(w: u32, h: u32, base: Vec<[u8; 4]>, srgb: bool) -> Vec<Level> {
    let decode = |t: &[u8; 4]| decode_texel(*t, srgb);
    let encode = |v: Vec4| -> [u8; 4] {
        if srgb {
            [
                crate::srgb::encode_nearest(v.x),
                crate::srgb::encode_nearest(v.y),
                crate::srgb::encode_nearest(v.z),
                encode_linear(v.w),
            ]
        } else {
            [
                encode_linear(v.x),
                encode_linear(v.y),
                encode_linear(v.z),
                encode_linear(v.w),
            ]
        }
    };
    let mut prev_lin: Vec<Vec4> = base.par_iter().map(decode).collect();
    let mut levels = vec![Level {
        w,
        h,
        avg: base,
        min: Vec::new(),
        max: Vec::new(),
    }];
    let (mut pw, mut ph) = (w as usize, h as usize);
    while pw > 1 || ph > 1 {
        let (nw, nh) = (pw.div_ceil(2), ph.div_ceil(2));
        let prev = &levels[levels.len() - 1];
        let (pmin, pmax) = (prev.min_texels(), prev.max_texels());
        let lin = &prev_lin;
        let row = |y: usize| -> Row {
            let mut r: Row = (
                Vec::with_capacity(nw),
                Vec::with_capacity(nw),
                Vec::with_capacity(nw),
                Vec::with_capacity(nw),
            );
            for x in 0..nw {
                let mut sum = Vec4::ZERO;
                let mut cnt = 0.0f32;
                let mut mn = [255u8; 4];
                let mut mx = [0u8; 4];
                for sy in [2 * y, 2 * y + 1] {
                    if sy >= ph {
                        continue;
                    }
                    for sx in [2 * x, 2 * x + 1] {
                        if sx >= pw {
                            continue;
                        }
                        let i = sy * pw + sx;
                        sum += lin[i];
                        cnt += 1.0;
                        mn = min4(mn, pmin[i]);
                        mx = max4(mx, pmax[i]);
                    }
                }
                let a = sum / cnt;
                r.0.push(encode(a));
                r.1.push(mn);
                r.2.push(mx);
                r.3.push(a);
            }
            r
        };
        let rows: Vec<Row> = if nw * nh >= 16384 {
            (0..nh).into_par_iter().map(row).collect()
        } else {
            (0..nh).map(row).collect()
        };
        let mut level = Level {
            w: nw as u32,
            h: nh as u32,
            avg: Vec::with_capacity(nw * nh),
            min: Vec::with_capacity(nw * nh),
            max: Vec::with_capacity(nw * nh),
        };
        let mut next_lin = Vec::with_capacity(nw * nh);
        for (a, mn, mx, l) in rows {
            level.avg.extend(a);
            level.min.extend(mn);
            level.max.extend(mx);
            next_lin.extend(l);
        }
        levels.push(level);
        prev_lin = next_lin;
        pw = nw;
        ph = nh;
    }
    levels
}

/// Decodes an encoded image (format from its content, or from `name`'s extension for formats
/// without a signature, such as TGA).
pub(crate) fn decode_image(bytes: &[u8], name: &str) -> Result<image::DynamicImage, String> {
    match image::load_from_memory(bytes) {
        Ok(img) => Ok(img),
        Err(first) => {
            let ext = Path::new(name)
                .extension()
                .and_then(image::ImageFormat::from_extension);
            match ext {
                Some(fmt) => {
                    image::load_from_memory_with_format(bytes, fmt).map_err(|e| e.to_string())
                }
                None => Err(first.to_string()),
            }
        }
    }
}

/// Decodes an image and builds its texture for the given use.
pub(crate) fn decode_texture(
    bytes: &[u8],
    name: &str,
    kind: TexKind,
    wrap_s: Wrap,
    wrap_t: Wrap,
) -> Result<Texture, String> {
    let img = decode_image(bytes, name)?;
    let (w, h) = (img.width(), img.height());
    if w == 0 || h == 0 {
        return Err("image has zero size".into());
    }
    let texels: Vec<[u8; 4]> = match kind {
        TexKind::Color => img
            .to_rgba8()
            .pixels()
            .map(|p| [p[0], p[1], p[2], p[3]])
            .collect(),
        TexKind::Alpha => {
            let rgba = img.to_rgba8();
            if img.color().has_alpha() && rgba.pixels().any(|p| p[3] != 255) {
                rgba.pixels().map(|p| [255, 255, 255, p[3]]).collect()
            } else {
                drop(rgba);
                img.to_luma8()
                    .pixels()
                    .map(|p| [255, 255, 255, p[0]])
                    .collect()
            }
        }
        TexKind::Height => img
            .to_luma8()
            .pixels()
            .map(|p| [p[0], p[0], p[0], 255])
            .collect(),
    };
    let srgb = kind == TexKind::Color;
    Ok(Texture::from_texels(
        w,
        h,
        texels,
        srgb,
        wrap_s,
        wrap_t,
        name.to_string(),
    ))
}
