//! Image files: the sRGB PNG and the auxiliary EXR, both written atomically.
//!
//! Auxiliary EXR channels (one layer, 32-bit, lossless; a pixel whose ray missed has `Z = +inf`,
//! `voxel.node = 0xFFFFFFFF` and zeros elsewhere):
//! - `Z` (f32): distance from the eye along the ray, in world units;
//! - `N.X`, `N.Y`, `N.Z` (f32): the hit voxel's decoded unit normal (world axes);
//! - `voxel.node` (u32): dword address of the hit voxel's parent descriptor;
//! - `voxel.child` (u32): its child slot 0..7;
//! - `level` (u32): the hit voxel's level;
//! - `iterations` (u32): traversal iterations of the ray.

use std::io::Cursor;
use std::path::Path;

use exr::prelude::*;

use super::{hit_attributes, Frame, RayGen};
use crate::io::write_atomic;
use crate::octree::Octree;

/// Write sRGB bytes (RGB, row-major) as PNG through a temporary file.
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> std::result::Result<(), String> {
    let img = image::RgbImage::from_raw(width, height, rgb.to_vec())
        .ok_or("image buffer size mismatch")?;
    let mut bytes = Vec::new();
    img.write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| e.to_string())?;
    write_atomic(path, &bytes).map_err(|e| e.to_string())
}

/// Write the auxiliary channels of a frame (see the module docs) through a temporary file.
pub fn write_aux(
    path: &Path,
    o: &Octree,
    f: &Frame,
    gen: &RayGen,
) -> std::result::Result<(), String> {
    let n = f.hits.len();
    let (mut node, mut child, mut level, mut iters) = (
        vec![u32::MAX; n],
        vec![0u32; n],
        vec![0u32; n],
        vec![0u32; n],
    );
    let mut channels = surface_channels(
        n,
        f.hits.iter().enumerate().filter_map(|(i, hit)| {
            let h = hit.as_ref()?;
            let (x, y) = (i as u32 % f.width, i as u32 / f.width);
            let d = gen.ray(x as f64 + 0.5, y as f64 + 0.5, 0.0).dir;
            let (_, nrm) = hit_attributes(o, h, d);
            (node[i], child[i], level[i], iters[i]) = (h.node, h.child, h.level, h.iterations);
            Some((i, (h.t as f64 * f.scale) as f32, nrm))
        }),
    );
    channels.extend([
        AnyChannel::new("voxel.node", FlatSamples::U32(node)),
        AnyChannel::new("voxel.child", FlatSamples::U32(child)),
        AnyChannel::new("level", FlatSamples::U32(level)),
        AnyChannel::new("iterations", FlatSamples::U32(iters)),
    ]);
    write_exr(path, f.width, f.height, channels)
}

/// The `Z`, `N.X`, `N.Y` and `N.Z` channels of an image of `n` pixels, from the hit pixels'
/// `(index, distance in world units, unit normal)`; a miss has `Z = +inf` and a zero normal.
/// Both auxiliary EXRs (voxels here, triangles in [`super::triangles`]) start with them.
pub(crate) fn surface_channels(
    n: usize,
    hits: impl Iterator<Item = (usize, f32, glam::Vec3)>,
) -> Vec<AnyChannel<FlatSamples>> {
    let (mut z, mut nx, mut ny, mut nz) = (
        vec![f32::INFINITY; n],
        vec![0f32; n],
        vec![0f32; n],
        vec![0f32; n],
    );
    for (i, t, nrm) in hits {
        z[i] = t;
        (nx[i], ny[i], nz[i]) = (nrm.x, nrm.y, nrm.z);
    }
    vec![
        AnyChannel::new("Z", FlatSamples::F32(z)),
        AnyChannel::new("N.X", FlatSamples::F32(nx)),
        AnyChannel::new("N.Y", FlatSamples::F32(ny)),
        AnyChannel::new("N.Z", FlatSamples::F32(nz)),
    ]
}

/// Write one lossless layer `aux` of the given channels through a temporary file. The bytes
/// depend only on the channels: the tiles are compressed in parallel but written in increasing
/// order (the `exr` crate's `FAST_LOSSLESS` leaves the order unspecified and writes each tile
/// as its compression finishes, so two runs differed).
pub fn write_exr(
    path: &Path,
    width: u32,
    height: u32,
    channels: Vec<AnyChannel<FlatSamples>>,
) -> std::result::Result<(), String> {
    let layer = Layer::new(
        (width as usize, height as usize),
        LayerAttributes::named("aux"),
        Encoding {
            line_order: LineOrder::Increasing,
            ..Encoding::FAST_LOSSLESS
        },
        AnyChannels::sort(SmallVec::from_vec(channels)),
    );
    let mut bytes = Vec::new();
    Image::from_layer(layer)
        .write()
        .to_buffered(Cursor::new(&mut bytes))
        .map_err(|e| e.to_string())?;
    write_atomic(path, &bytes).map_err(|e| e.to_string())
}
