//! Auxiliary EXR comparison (voxel aux from `esvo render --aux`, or triangle aux from
//! [`crate::render::triangles::write_triangle_aux`]): hit masks, depths, normals, ids.

use std::path::Path;

use exr::prelude::{FlatSamples, ReadChannels, ReadLayers};

use super::stats::Summary;
use super::{check_size, CompareError};

/// What wrote an aux file, told by its channels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum AuxKind {
    /// Has `voxel.node` and `voxel.child`.
    Voxel,
    /// Has `triangle`.
    Triangle,
    /// Only `Z` (and perhaps normals).
    Other,
}

/// The comparison of two aux files (`B` the reference). A pixel *hits* where its `Z` is finite.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AuxDiff {
    pub width: u32,
    pub height: u32,
    pub kind_a: AuxKind,
    pub kind_b: AuxKind,
    pub pixels: u64,
    pub hits_a: u64,
    pub hits_b: u64,
    /// Pixels where both hit: the set the depth, normal and id statistics are over.
    pub both_hit: u64,
    /// Fraction of all pixels where exactly one of the two hits.
    pub hit_mismatch: f64,
    /// Relative depth error `|z_A - z_B| / z_B`.
    pub depth_error_mean: f64,
    pub depth_error_p50: f64,
    pub depth_error_p99: f64,
    pub depth_error_max: f64,
    /// `|z_A - z_B|` in leaf voxels (when a leaf voxel size was given).
    pub depth_voxels_p50: Option<f64>,
    pub depth_voxels_p99: Option<f64>,
    pub depth_voxels_max: Option<f64>,
    /// Angle between the normals in degrees, over pixels where both hit and both carry a
    /// non-zero normal (`None` when either file has no normal channels).
    pub normal_error_p50: Option<f64>,
    pub normal_error_p99: Option<f64>,
    pub normal_error_max: Option<f64>,
    /// Fraction of both-hit pixels that hit the same voxel (`voxel.node`, `voxel.child`);
    /// `None` unless both files are voxel aux files.
    pub same_voxel: Option<f64>,
    /// Fraction of both-hit pixels that hit the same triangle; `None` unless both files are
    /// triangle aux files.
    pub same_triangle: Option<f64>,
}

struct Aux {
    size: (u32, u32),
    z: Vec<f32>,
    normal: Option<[Vec<f32>; 3]>,
    voxel: Option<(Vec<u32>, Vec<u32>)>,
    triangle: Option<Vec<u32>>,
}

impl Aux {
    fn kind(&self) -> AuxKind {
        if self.voxel.is_some() {
            AuxKind::Voxel
        } else if self.triangle.is_some() {
            AuxKind::Triangle
        } else {
            AuxKind::Other
        }
    }
}

fn read_aux(path: &Path) -> Result<Aux, CompareError> {
    let img = exr::prelude::read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .map_err(|e| CompareError::read(path, e))?;
    let layer = img.layer_data;
    let size = (layer.size.0 as u32, layer.size.1 as u32);
    let format = |message: String| CompareError::Format {
        file: path.to_path_buf(),
        message,
    };
    let find = |name: &str| {
        layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.eq(name))
            .map(|c| &c.sample_data)
    };
    let floats = |name: &str| -> Option<Vec<f32>> {
        find(name).map(|s| match s {
            FlatSamples::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            FlatSamples::F32(v) => v.clone(),
            FlatSamples::U32(v) => v.iter().map(|&x| x as f32).collect(),
        })
    };
    let ids = |name: &str| -> Result<Option<Vec<u32>>, CompareError> {
        match find(name) {
            None => Ok(None),
            Some(FlatSamples::U32(v)) => Ok(Some(v.clone())),
            Some(_) => Err(format(format!("channel {name} is not u32"))),
        }
    };
    let z = floats("Z").ok_or_else(|| format("no Z channel (not an esvo aux file?)".into()))?;
    let normal = match (floats("N.X"), floats("N.Y"), floats("N.Z")) {
        (Some(x), Some(y), Some(z)) => Some([x, y, z]),
        _ => None,
    };
    let voxel = match (ids("voxel.node")?, ids("voxel.child")?) {
        (Some(n), Some(c)) => Some((n, c)),
        _ => None,
    };
    Ok(Aux {
        size,
        z,
        normal,
        voxel,
        triangle: ids("triangle")?,
    })
}

fn angle_degrees(a: [f32; 3], b: [f32; 3]) -> Option<f64> {
    let a = glam::DVec3::from_array(a.map(|v| v as f64));
    let b = glam::DVec3::from_array(b.map(|v| v as f64));
    if a.length_squared() < 1e-12 || b.length_squared() < 1e-12 {
        return None;
    }
    Some(a.cross(b).length().atan2(a.dot(b)).to_degrees())
}

/// Compare two aux EXRs (`b` the reference). `leaf_voxel_size` (world units) adds the depth
/// error in leaf voxels.
pub fn diff_aux(a: &Path, b: &Path, leaf_voxel_size: Option<f32>) -> Result<AuxDiff, CompareError> {
    let xa = read_aux(a)?;
    let xb = read_aux(b)?;
    check_size(a, xa.size, b, xb.size)?;
    let n = xa.z.len();
    let (mut hits_a, mut hits_b, mut mismatch) = (0u64, 0u64, 0u64);
    let mut both = Vec::new();
    for i in 0..n {
        let (ha, hb) = (xa.z[i].is_finite(), xb.z[i].is_finite());
        hits_a += ha as u64;
        hits_b += hb as u64;
        mismatch += (ha != hb) as u64;
        if ha && hb {
            both.push(i);
        }
    }
    let mut rel: Vec<f64> = both
        .iter()
        .map(|&i| {
            let (za, zb) = (xa.z[i] as f64, xb.z[i] as f64);
            let d = (za - zb).abs();
            if d == 0.0 {
                0.0
            } else {
                d / zb.abs()
            }
        })
        .collect();
    let rel = Summary::of(&mut rel);
    let vox = leaf_voxel_size.map(|s| {
        let mut v: Vec<f64> = both
            .iter()
            .map(|&i| (xa.z[i] as f64 - xb.z[i] as f64).abs() / s as f64)
            .collect();
        Summary::of(&mut v)
    });
    let normal = match (&xa.normal, &xb.normal) {
        (Some(na), Some(nb)) => {
            let mut v: Vec<f64> = both
                .iter()
                .filter_map(|&i| {
                    angle_degrees(
                        [na[0][i], na[1][i], na[2][i]],
                        [nb[0][i], nb[1][i], nb[2][i]],
                    )
                })
                .collect();
            Some(Summary::of(&mut v))
        }
        _ => None,
    };
    let fraction = |same: usize| {
        if both.is_empty() {
            0.0
        } else {
            same as f64 / both.len() as f64
        }
    };
    let same_voxel = match (&xa.voxel, &xb.voxel) {
        (Some((na, ca)), Some((nb, cb))) => Some(fraction(
            both.iter()
                .filter(|&&i| na[i] == nb[i] && ca[i] == cb[i])
                .count(),
        )),
        _ => None,
    };
    let same_triangle = match (&xa.triangle, &xb.triangle) {
        (Some(ta), Some(tb)) => Some(fraction(both.iter().filter(|&&i| ta[i] == tb[i]).count())),
        _ => None,
    };
    Ok(AuxDiff {
        width: xa.size.0,
        height: xa.size.1,
        kind_a: xa.kind(),
        kind_b: xb.kind(),
        pixels: n as u64,
        hits_a,
        hits_b,
        both_hit: both.len() as u64,
        hit_mismatch: if n == 0 {
            0.0
        } else {
            mismatch as f64 / n as f64
        },
        depth_error_mean: rel.mean,
        depth_error_p50: rel.p50,
        depth_error_p99: rel.p99,
        depth_error_max: rel.max,
        depth_voxels_p50: vox.map(|s| s.p50),
        depth_voxels_p99: vox.map(|s| s.p99),
        depth_voxels_max: vox.map(|s| s.max),
        normal_error_p50: normal.map(|s| s.p50),
        normal_error_p99: normal.map(|s| s.p99),
        normal_error_max: normal.map(|s| s.max),
        same_voxel,
        same_triangle,
    })
}
