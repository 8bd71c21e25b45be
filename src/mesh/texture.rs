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

use glam::{Vec2, Vec4};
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
        let bytes = read_file(path)?;
        let name = path.display().to_string();
        decode_texture(&bytes, &name, TexKind::Color, Wrap::Repeat, Wrap::Repeat).map_err(|m| {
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
