//! `esvo build`: a mesh file into an `.esvo` file ([`build_file`]), and what it made
//! ([`BuildReport`], that command's `--json`).

use std::path::{Path, PathBuf};

use super::{build_slice::SliceOptions, build_slices, BuildOptions, Progress};
use crate::mesh::{self, LoadOptions};

/// What a running [`build_file`] tells its caller besides [`Progress`].
pub enum BuildEvent<'a> {
    /// A warning of the mesh (missing texture, skipped degenerate triangles).
    Warning(&'a str),
    /// The octree is built; the file is being written.
    Writing,
}

/// The `--json` object of `esvo build` (docs/CLI.md).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BuildReport {
    pub input: PathBuf,
    pub output: PathBuf,
    pub triangles: usize,
    pub levels: u32,
    pub contours: bool,
    pub attributes: &'static str,
    pub voxels: u64,
    /// The in-memory octree.
    pub bytes: u64,
    pub file_bytes: u64,
    pub bytes_per_voxel: f64,
    pub seconds: f64,
    pub peak_rss_bytes: u64,
    /// User + system CPU seconds of the process.
    pub cpu_seconds: f64,
    pub threads: usize,
    pub warnings: Vec<String>,
    pub color_varies: bool,
    pub uniform_color: Option<[u8; 4]>,
    pub contour_voxels: usize,
    pub build_slices: usize,
    pub build_data_bytes: u64,
    /// What the mesh reader did (polygons triangulated, degenerate triangles skipped, vertex
    /// colours, texture transforms, the offset removed).
    pub reader: mesh::LoadReport,
    /// With `--displacement`: what the displacement made (`null` without).
    pub displacement: Option<mesh::displace::DisplaceReport>,
}

/// Load the mesh `input` (`strict`: a missing texture or material is an error), build it with
/// `opts` on the current rayon pool (build data of unbuilt slices in an unnamed file in
/// `output`'s folder) and write the octree to `output` atomically. With `displacement`, the
/// mesh is built displaced for `opts.levels` ([`super::displaced`]). Errors name the file.
pub fn build_file(
    input: &Path,
    output: &Path,
    opts: &BuildOptions,
    strict: bool,
    displacement: Option<&mesh::displace::Displacement>,
    progress: &Progress,
    on: &dyn Fn(BuildEvent),
) -> Result<BuildReport, String> {
    let start = std::time::Instant::now();
    let load = LoadOptions {
        strict,
        height_maps: displacement.is_some(),
    };
    let mesh = mesh::load(input, &load).map_err(|e| e.to_string())?;
    let mut warnings = mesh.report.warnings.clone();
    if mesh.report.degenerate_skipped > 0 {
        warnings.push(format!(
            "{} degenerate triangles skipped",
            mesh.report.degenerate_skipped
        ));
    }
    for w in &warnings {
        on(BuildEvent::Warning(w));
    }
    let slice_opts = SliceOptions {
        dir: Some(
            output
                .parent()
                .filter(|p| !p.as_os_str().is_empty())
                .map_or_else(|| PathBuf::from("."), PathBuf::from),
        ),
        ..Default::default()
    };
    let at = |path: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    let (built, slices, displaced) = match displacement {
        None => {
            let (b, s) =
                build_slices(&mesh, opts, progress, &slice_opts).map_err(|e| at(input, &e))?;
            (b, s, None)
        }
        Some(d) => {
            let with_maps = d
                .with_maps(&mesh)
                .map_err(|e| format!("{}: {e}", input.display()))?;
            let (b, s, r) = super::displaced::build_displaced(
                &with_maps,
                opts,
                &d.options(opts.levels),
                progress,
                &slice_opts,
            )
            .map_err(|e| at(input, &e))?;
            (b, s, Some(r))
        }
    };
    on(BuildEvent::Writing);
    let file_bytes = crate::octree::file::write(output, &built.tree, built.transform)
        .map_err(|e| at(output, &e))?;
    let octree = crate::octree::layout(&built.tree, built.transform).map_err(|e| at(output, &e))?;
    let voxels = built.tree.voxel_count();
    let bytes = octree.bytes();
    Ok(BuildReport {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        triangles: mesh.triangles.len(),
        levels: opts.levels,
        contours: opts.contours,
        attributes: opts.attributes.name(),
        voxels,
        bytes,
        file_bytes,
        bytes_per_voxel: if voxels > 0 {
            bytes as f64 / voxels as f64
        } else {
            0.0
        },
        seconds: start.elapsed().as_secs_f64(),
        peak_rss_bytes: peak_rss_bytes(),
        cpu_seconds: super::shard::process_usage().0,
        threads: rayon::current_num_threads(),
        warnings,
        color_varies: built.color_varies,
        uniform_color: built.uniform_color,
        contour_voxels: built.tree.contours.len(),
        build_slices: slices.len(),
        build_data_bytes: slices.iter().map(|s| s.data_bytes as u64).sum(),
        reader: mesh.report,
        displacement: displaced,
    })
}

/// Peak resident set size of this process, from /proc (0 where unavailable).
pub fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}
