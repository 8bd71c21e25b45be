//! PNG comparison: FLIP (NVIDIA's perceptual error, LDR, through `nv-flip`) and PSNR.

use std::path::Path;

use super::stats::Summary;
use super::{check_size, CompareError};

/// The comparison of two PNGs (`B` the reference).
#[derive(Clone, Debug, serde::Serialize)]
pub struct PngDiff {
    pub width: u32,
    pub height: u32,
    /// Mean per-pixel FLIP error (0: identical .. 1).
    pub flip_mean: f64,
    pub flip_p50: f64,
    pub flip_p90: f64,
    pub flip_p99: f64,
    pub flip_max: f64,
    /// PSNR in dB over the 8-bit sRGB channels (RGB, peak 255); `f64::INFINITY` for identical
    /// images (serialised by `serde_json` as `null`).
    pub psnr: f64,
    /// Per-pixel FLIP errors, row-major.
    #[serde(skip)]
    pub flip_map: Vec<f32>,
    /// The FLIP error map through the magma colour map, RGB8 row-major (see
    /// [`PngDiff::write_heatmap`]).
    #[serde(skip)]
    pub heatmap: Vec<u8>,
}

impl PngDiff {
    /// Write [`PngDiff::heatmap`] as a PNG (atomically).
    pub fn write_heatmap(&self, path: &Path) -> Result<(), CompareError> {
        crate::render::output::write_png(path, self.width, self.height, &self.heatmap).map_err(
            |message| CompareError::Write {
                file: path.to_path_buf(),
                message,
            },
        )
    }
}

fn load_rgb8(path: &Path) -> Result<image::RgbImage, CompareError> {
    let img = image::ImageReader::open(path)
        .map_err(|e| CompareError::read(path, e))?
        .with_guessed_format()
        .map_err(|e| CompareError::read(path, e))?
        .decode()
        .map_err(|e| CompareError::read(path, e))?;
    Ok(img.into_rgb8())
}

/// PSNR in dB of two equally sized RGB8 buffers; `+inf` when identical.
pub(crate) fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let se: u64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = x as i64 - y as i64;
            (d * d) as u64
        })
        .sum();
    if se == 0 {
        return f64::INFINITY;
    }
    let mse = se as f64 / a.len() as f64;
    10.0 * (255.0f64 * 255.0 / mse).log10()
}

/// Compare two images (PNG or anything the `image` crate reads; alpha is dropped): FLIP with
/// `b` as the reference at the default 67 pixels per degree, and PSNR.
pub fn diff_png(a: &Path, b: &Path) -> Result<PngDiff, CompareError> {
    let ia = load_rgb8(a)?;
    let ib = load_rgb8(b)?;
    check_size(a, ia.dimensions(), b, ib.dimensions())?;
    let (w, h) = ia.dimensions();
    Ok(diff_rgb8(w, h, ia.as_raw(), ib.as_raw()))
}

/// [`diff_png`] of two RGB8 images in memory (`b` the reference), both `w × h` (panics
/// otherwise).
pub fn diff_rgb8(w: u32, h: u32, a: &[u8], b: &[u8]) -> PngDiff {
    let n = w as usize * h as usize * 3;
    assert!(
        a.len() == n && b.len() == n,
        "diff_rgb8: buffers are not {w}x{h} RGB8"
    );
    let test = nv_flip::FlipImageRgb8::with_data(w, h, a);
    let reference = nv_flip::FlipImageRgb8::with_data(w, h, b);
    let map = nv_flip::flip(reference, test, nv_flip::DEFAULT_PIXELS_PER_DEGREE);
    let heatmap = map.apply_color_lut(&nv_flip::magma_lut()).to_vec();
    let flip_map = map.to_vec();
    let mut values: Vec<f64> = flip_map.iter().map(|&v| v as f64).collect();
    let s = Summary::of(&mut values);
    PngDiff {
        width: w,
        height: h,
        flip_mean: s.mean,
        flip_p50: s.p50,
        flip_p90: s.p90,
        flip_p99: s.p99,
        flip_max: s.max,
        psnr: psnr(a, b),
        flip_map,
        heatmap,
    }
}
