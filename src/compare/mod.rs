//! Image comparison for `esvo diff A B`: PNGs by FLIP and PSNR ([`diff_png`]), auxiliary EXRs
//! by hit masks, depths, normals and voxel ids ([`diff_aux`]), and pass/fail [`Thresholds`].
//!
//! `B` is the reference (the ground truth) and `A` the image under test: FLIP runs with `B` as
//! its reference image and relative depth errors are `|z_A - z_B| / z_B`.
//!
//! Percentiles are nearest-rank over the exact per-pixel values (`p50` of `n` values is the
//! `ceil(0.5·n)`-th smallest). Statistics over an empty set (no pixel both hit) are 0.

mod auxiliary;
mod frames;
mod png;
mod stats;

use std::path::{Path, PathBuf};

pub use auxiliary::{diff_aux, AuxDiff, AuxKind};
pub use frames::{diff_frames, FrameDiff};
pub use png::{diff_png, diff_rgb8, PngDiff};
pub use stats::{percentile, Summary};

/// Why two images cannot be compared. Every variant names the file(s).
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    /// Missing, unreadable or undecodable file.
    #[error("{}: cannot read: {message}", .file.display())]
    Read { file: PathBuf, message: String },
    /// Readable but not what is expected (no `Z` channel, unusable channel type, ...).
    #[error("{}: {message}", .file.display())]
    Format { file: PathBuf, message: String },
    /// The two images differ in size.
    #[error("size mismatch: {} is {}x{}, {} is {}x{}", .a.display(), .a_size.0, .a_size.1, .b.display(), .b_size.0, .b_size.1)]
    Size {
        a: PathBuf,
        a_size: (u32, u32),
        b: PathBuf,
        b_size: (u32, u32),
    },
    /// A PNG compared with an EXR (or the other way round).
    #[error("{} and {}: both must be PNG or both EXR", .a.display(), .b.display())]
    Kinds { a: PathBuf, b: PathBuf },
    /// An output (heat map) could not be written.
    #[error("{}: cannot write: {message}", .file.display())]
    Write { file: PathBuf, message: String },
}

impl CompareError {
    pub(crate) fn read(file: &Path, e: impl std::fmt::Display) -> Self {
        CompareError::Read {
            file: file.to_path_buf(),
            message: e.to_string(),
        }
    }
}

pub(crate) fn check_size(
    a: &Path,
    a_size: (u32, u32),
    b: &Path,
    b_size: (u32, u32),
) -> Result<(), CompareError> {
    if a_size != b_size {
        return Err(CompareError::Size {
            a: a.to_path_buf(),
            a_size,
            b: b.to_path_buf(),
            b_size,
        });
    }
    Ok(())
}

/// Pass criteria; `None` leaves a criterion unchecked.
///
/// A criterion that is set but whose statistic is unavailable (its kind of diff not given)
/// fails, so a mistyped invocation cannot pass silently.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Thresholds {
    /// Largest allowed [`PngDiff::flip_mean`].
    pub max_flip_mean: Option<f64>,
    /// Largest allowed [`PngDiff::flip_p99`].
    pub max_flip_p99: Option<f64>,
    /// Largest allowed [`AuxDiff::hit_mismatch`] (fraction of all pixels).
    pub max_hit_mismatch: Option<f64>,
    /// Largest allowed [`AuxDiff::depth_error_p99`] (relative depth error).
    pub max_depth_error: Option<f64>,
}

impl Thresholds {
    /// One line per failed criterion (empty: pass).
    pub fn failures(&self, png: Option<&PngDiff>, aux: Option<&AuxDiff>) -> Vec<String> {
        let mut out = Vec::new();
        let mut test = |name: &str, limit: Option<f64>, value: Option<f64>| {
            let Some(limit) = limit else { return };
            match value {
                None => out.push(format!("{name}: no data to check against {limit}")),
                Some(v) if v.is_nan() || v > limit => out.push(format!("{name}: {v} > {limit}")),
                Some(_) => {}
            }
        };
        test("flip_mean", self.max_flip_mean, png.map(|p| p.flip_mean));
        test("flip_p99", self.max_flip_p99, png.map(|p| p.flip_p99));
        test(
            "hit_mismatch",
            self.max_hit_mismatch,
            aux.map(|a| a.hit_mismatch),
        );
        test(
            "depth_error_p99",
            self.max_depth_error,
            aux.map(|a| a.depth_error_p99),
        );
        out
    }

    /// Whether every set criterion holds (see [`Thresholds::failures`]).
    pub fn check(&self, png: Option<&PngDiff>, aux: Option<&AuxDiff>) -> bool {
        self.failures(png, aux).is_empty()
    }
}

/// Compare the files `a` and `b` (the reference), two PNGs ([`diff_png`]; `heatmap`: write the
/// FLIP heat map there) or two aux EXRs ([`diff_aux`]; `leaf_voxel`: the leaf voxel's world
/// size, for depth errors in voxels), against `thresholds`: `esvo diff`.
pub fn diff_files(
    a: &Path,
    b: &Path,
    heatmap: Option<&Path>,
    thresholds: &Thresholds,
    leaf_voxel: Option<f32>,
) -> Result<DiffReport, CompareError> {
    let ext = |p: &Path| {
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
    };
    let (ea, eb) = (ext(a), ext(b));
    if ea != eb {
        return Err(CompareError::Kinds {
            a: a.to_path_buf(),
            b: b.to_path_buf(),
        });
    }
    let (png, aux) = match ea.as_deref() {
        Some("png") => (Some(diff_png(a, b)?), None),
        Some("exr") => (None, Some(diff_aux(a, b, leaf_voxel)?)),
        _ => {
            return Err(CompareError::Format {
                file: a.to_path_buf(),
                message: "expected a .png or .exr file".into(),
            })
        }
    };
    if let (Some(p), Some(out)) = (&png, heatmap) {
        p.write_heatmap(out)?;
    }
    let failures = thresholds.failures(png.as_ref(), aux.as_ref());
    Ok(DiffReport {
        pass: failures.is_empty(),
        failures,
        png: png.map(|diff| PngPair {
            diff,
            hit_mismatch: None,
            depth_error_p50: None,
            depth_error_p99: None,
            same_voxel: None,
        }),
        aux: aux.map(|diff| AuxPair {
            diff,
            flip_mean: None,
            flip_p99: None,
            psnr: None,
        }),
    })
}

/// The `--json` object of `esvo diff` (docs/CLI.md): the pass, the failed criteria and the
/// statistics of the pair, with the headline statistics of the other kind of pair `null`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DiffReport {
    pub pass: bool,
    /// One line per failed criterion ([`Thresholds::failures`]).
    pub failures: Vec<String>,
    #[serde(flatten)]
    pub png: Option<PngPair>,
    #[serde(flatten)]
    pub aux: Option<AuxPair>,
}

/// [`DiffReport`] of two PNGs (`psnr` is `null` for identical images: serde_json writes
/// infinity as `null`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct PngPair {
    #[serde(flatten)]
    pub diff: PngDiff,
    /// Always `null`: aux statistics.
    pub hit_mismatch: Option<f64>,
    pub depth_error_p50: Option<f64>,
    pub depth_error_p99: Option<f64>,
    pub same_voxel: Option<f64>,
}

/// [`DiffReport`] of two aux EXRs.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AuxPair {
    #[serde(flatten)]
    pub diff: AuxDiff,
    /// Always `null`: PNG statistics.
    pub flip_mean: Option<f64>,
    pub flip_p99: Option<f64>,
    pub psnr: Option<f64>,
}
