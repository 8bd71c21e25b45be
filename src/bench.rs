//! `esvo bench`: run time against error. For each scene, level and variant (cubes or
//! contours; backend; beam off or on) it builds the octree, renders the cameras as voxels and
//! as triangles (the obvhs baseline, same run), and measures speed and the error against the
//! triangles. Results go to a CSV, a JSON and a PNG plot of Mrays/s against error.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use crate::build::{self, BuildOptions};
use crate::compare::{diff_aux, diff_png};
use crate::mesh::{self, LoadOptions};
use crate::render::{self, output, triangles as tr, Backend, Camera, Shade, Tracer, TracerOptions};

/// One measured configuration (means over the cameras).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    pub scene: String,
    pub level: u32,
    pub variant: String,
    pub backend: String,
    pub beam: bool,
    pub build_seconds: f64,
    pub voxels: u64,
    pub bytes: u64,
    pub bytes_per_voxel: f64,
    pub mrays_per_s: f64,
    pub triangle_mrays_per_s: f64,
    pub speed_ratio: f64,
    pub hit_mismatch: f64,
    pub depth_error_p50_voxels: f64,
    pub depth_error_p99_voxels: f64,
    pub flip_mean: f64,
}

/// What to measure.
pub struct BenchOptions {
    pub levels: Vec<u32>,
    pub width: u32,
    pub height: u32,
    /// `None`: one camera framing each scene.
    pub cameras: Option<Vec<Camera>>,
    pub out: PathBuf,
    /// Also render with the Vulkan ray caster (its Mrays/s from kernel time).
    pub vulkan: bool,
    /// Frames per camera and variant, each followed by a triangle frame of the same camera
    /// (the triangle speed of a row is measured beside it); the fastest of each counts (≥ 1).
    /// The first frame of a process or of a freshly built octree pays one-time costs (page
    /// faults of fresh memory, cold caches, thread wake-up) that would otherwise weigh on one
    /// side only.
    pub repeat: u32,
}

/// The highest of `n` (at least one) voxel and triangle speeds, their frames taking turns so
/// that both see the same machine (a load that changes during the run would otherwise bias
/// the ratio).
fn side_by_side(
    n: u32,
    mut voxels: impl FnMut() -> Result<f64, String>,
    mut triangles: impl FnMut() -> f64,
) -> Result<(f64, f64), String> {
    let (mut v, mut t) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    for _ in 0..n.max(1) {
        v = v.max(voxels()?);
        t = t.max(triangles());
    }
    Ok((v, t))
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Run the benchmark; `step` is called after each render (for a progress bar).
pub fn run(
    scenes: &[PathBuf],
    opts: &BenchOptions,
    step: &dyn Fn(&str),
) -> Result<Vec<BenchRow>, String> {
    let (w, h) = (opts.width, opts.height);
    let tmp = opts.out.join("frames");
    std::fs::create_dir_all(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
    let mut rows = Vec::new();
    for path in scenes {
        let name = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("scene")
            .to_string();
        let m = mesh::load(path, &LoadOptions::default()).map_err(|e| e.to_string())?;
        let scene = tr::TriangleScene::new(&m).map_err(|e| format!("{}: {e}", path.display()))?;
        let cams = opts
            .cameras
            .clone()
            .unwrap_or_else(|| vec![Camera::framing(&scene.transform)]);
        // The truth, once per camera (its speed is measured beside each variant's).
        for (i, cam) in cams.iter().enumerate() {
            let f = tr::render_triangles(&scene, &m, cam, &scene.transform, w, h);
            let png = tmp.join(format!("{name}-{i}-triangles.png"));
            output::write_png(
                &png,
                w,
                h,
                &render::to_srgb8(&tr::shade_triangles(&m, &f, Shade::Color)),
            )?;
            tr::write_triangle_aux(&tmp.join(format!("{name}-{i}-triangles.exr")), &m, &f)?;
        }
        step(&format!("{name}: triangles"));
        let tri_frame = |cam: &Camera| {
            tr::render_triangles(&scene, &m, cam, &scene.transform, w, h).mrays_per_second()
        };
        for &level in &opts.levels {
            for contours in [false, true] {
                let variant = if contours { "contours" } else { "cubes" };
                let start = std::time::Instant::now();
                let b = build::build(
                    &m,
                    &BuildOptions {
                        levels: level,
                        contours,
                        ..Default::default()
                    },
                    &AtomicU64::new(0),
                )
                .map_err(|e| e.to_string())?;
                let build_seconds = start.elapsed().as_secs_f64();
                let o = crate::octree::layout(&b.tree, b.transform).map_err(|e| e.to_string())?;
                crate::octree::validate::validate(&o).map_err(|e| e.to_string())?;
                let voxels = b.tree.voxel_count();
                let leaf = (b.transform.size * (-(level as f64)).exp2()) as f32;
                let tracer_opts = |backend, beam, contours| TracerOptions {
                    backend,
                    beam,
                    contours,
                    ..Default::default()
                };
                // Errors: from the packet backend with the beam (all variants give the same hits).
                let (mut hm, mut d50, mut d99, mut flip) = (vec![], vec![], vec![], vec![]);
                let mut errors = Tracer::new(&o, tracer_opts(Backend::Cpu, true, true))
                    .map_err(|e| e.to_string())?;
                for (i, cam) in cams.iter().enumerate() {
                    let f = errors.render(&o, cam, w, h).map_err(|e| e.to_string())?;
                    let (png, exr) = (
                        tmp.join(format!("{name}-{i}-voxels.png")),
                        tmp.join(format!("{name}-{i}-voxels.exr")),
                    );
                    f.write(&o, &png, Some(&exr))?;
                    let a = diff_aux(
                        &exr,
                        &tmp.join(format!("{name}-{i}-triangles.exr")),
                        Some(leaf),
                    )
                    .map_err(|e| e.to_string())?;
                    let p = diff_png(&png, &tmp.join(format!("{name}-{i}-triangles.png")))
                        .map_err(|e| e.to_string())?;
                    hm.push(a.hit_mismatch);
                    d50.push(a.depth_voxels_p50.unwrap_or(0.0));
                    d99.push(a.depth_voxels_p99.unwrap_or(0.0));
                    flip.push(p.flip_mean);
                }
                let mut backends = vec![Backend::CpuScalar, Backend::Cpu];
                if opts.vulkan {
                    backends.push(Backend::Vulkan);
                }
                for backend in backends {
                    let mut tracer = Tracer::new(&o, tracer_opts(backend, false, contours))
                        .map_err(|e| e.to_string())?;
                    for beam in [false, true] {
                        tracer
                            .set_options(tracer_opts(backend, beam, contours))
                            .map_err(|e| e.to_string())?;
                        let (mut speeds, mut tri) = (Vec::new(), Vec::new());
                        for cam in &cams {
                            let (v, t) = side_by_side(
                                opts.repeat,
                                || {
                                    let f =
                                        tracer.trace(&o, cam, w, h).map_err(|e| e.to_string())?;
                                    Ok(f.mrays_per_s())
                                },
                                || tri_frame(cam),
                            )?;
                            speeds.push(v);
                            tri.push(t);
                        }
                        let (mrays, tri_mrays) = (mean(&speeds), mean(&tri));
                        rows.push(BenchRow {
                            scene: name.clone(),
                            level,
                            variant: variant.into(),
                            backend: backend.name().into(),
                            beam,
                            build_seconds,
                            voxels,
                            bytes: o.bytes(),
                            bytes_per_voxel: if voxels > 0 {
                                o.bytes() as f64 / voxels as f64
                            } else {
                                0.0
                            },
                            mrays_per_s: mrays,
                            triangle_mrays_per_s: tri_mrays,
                            speed_ratio: mrays / tri_mrays.max(1e-12),
                            hit_mismatch: mean(&hm),
                            depth_error_p50_voxels: mean(&d50),
                            depth_error_p99_voxels: mean(&d99),
                            flip_mean: mean(&flip),
                        });
                        step(&format!(
                            "{name}: level {level} {variant} {} beam {}",
                            backend.name(),
                            if beam { "on" } else { "off" }
                        ));
                    }
                }
            }
        }
    }
    Ok(rows)
}

/// The `--json` object of `esvo bench` (docs/CLI.md): the files written and the rows.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchReport {
    pub output: PathBuf,
    pub csv: PathBuf,
    pub json: PathBuf,
    pub plot: PathBuf,
    pub rows: Vec<BenchRow>,
}

impl BenchReport {
    /// The report of `rows` written into `dir` by [`write_outputs`].
    pub fn new(dir: &Path, rows: Vec<BenchRow>) -> BenchReport {
        BenchReport {
            output: dir.to_path_buf(),
            csv: dir.join("bench.csv"),
            json: dir.join("bench.json"),
            plot: dir.join("bench.png"),
            rows,
        }
    }
}

/// Write `bench.csv`, `bench.json` and `bench.png` into `dir`.
pub fn write_outputs(dir: &Path, rows: &[BenchRow]) -> Result<(), String> {
    let io = |p: &Path, e: &dyn std::fmt::Display| format!("{}: {e}", p.display());
    let mut csv = String::from("scene,level,variant,backend,beam,build_seconds,voxels,bytes,bytes_per_voxel,mrays_per_s,triangle_mrays_per_s,speed_ratio,hit_mismatch,depth_error_p50_voxels,depth_error_p99_voxels,flip_mean\n");
    for r in rows {
        csv += &format!(
            "{},{},{},{},{},{:.4},{},{},{:.4},{:.4},{:.4},{:.4},{:.6},{:.4},{:.4},{:.5}\n",
            r.scene,
            r.level,
            r.variant,
            r.backend,
            r.beam,
            r.build_seconds,
            r.voxels,
            r.bytes,
            r.bytes_per_voxel,
            r.mrays_per_s,
            r.triangle_mrays_per_s,
            r.speed_ratio,
            r.hit_mismatch,
            r.depth_error_p50_voxels,
            r.depth_error_p99_voxels,
            r.flip_mean
        );
    }
    let p = dir.join("bench.csv");
    crate::io::write_atomic(&p, csv.as_bytes()).map_err(|e| io(&p, &e))?;
    let p = dir.join("bench.json");
    let json = serde_json::to_vec_pretty(rows).map_err(|e| io(&p, &e))?;
    crate::io::write_atomic(&p, &json).map_err(|e| io(&p, &e))?;
    plot(&dir.join("bench.png"), rows)
}

/// A font for the plot's text, from the usual system locations (`None`: a plot without text).
fn font() -> Option<&'static [u8]> {
    let paths = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/TTF/DejaVuSans.ttf",
        "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    ];
    paths
        .iter()
        .find_map(|p| std::fs::read(p).ok())
        .map(|b| &*Box::leak(b.into_boxed_slice()))
}

/// Mrays/s (y) against FLIP mean (x), one curve per scene and variant, levels as points.
fn plot(path: &Path, rows: &[BenchRow]) -> Result<(), String> {
    use plotters::prelude::*;
    let text = font().is_some_and(|f| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, f).is_ok()
    });
    let (w, h) = (960u32, 640u32);
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let xmax = rows.iter().map(|r| r.flip_mean).fold(0.01, f64::max) * 1.1;
        let ymax = rows
            .iter()
            .map(|r| r.mrays_per_s.max(r.triangle_mrays_per_s))
            .fold(0.1, f64::max)
            * 1.1;
        let mut builder = ChartBuilder::on(&root);
        builder
            .margin(20)
            .x_label_area_size(if text { 40 } else { 10 })
            .y_label_area_size(if text { 60 } else { 10 });
        if text {
            builder.caption(
                "esvo bench: Mrays/s against error (FLIP mean vs triangles)",
                ("sans-serif", 22),
            );
        }
        let mut chart = builder
            .build_cartesian_2d(0.0..xmax, 0.0..ymax)
            .map_err(|e| e.to_string())?;
        if text {
            chart
                .configure_mesh()
                .x_desc("FLIP mean against triangles")
                .y_desc("Mrays/s")
                .draw()
                .map_err(|e| e.to_string())?;
        } else {
            chart
                .configure_mesh()
                .disable_x_mesh()
                .disable_y_mesh()
                .x_labels(0)
                .y_labels(0)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        let mut keys: Vec<(String, String, String, bool)> = rows
            .iter()
            .map(|r| {
                (
                    r.scene.clone(),
                    r.variant.clone(),
                    r.backend.clone(),
                    r.beam,
                )
            })
            .collect();
        keys.dedup();
        keys.sort();
        keys.dedup();
        for (i, k) in keys.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let mut pts: Vec<(f64, f64)> = rows
                .iter()
                .filter(|r| (&r.scene, &r.variant, &r.backend, r.beam) == (&k.0, &k.1, &k.2, k.3))
                .map(|r| (r.flip_mean, r.mrays_per_s))
                .collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let s = chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(|e| e.to_string())?;
            if text {
                let label = format!(
                    "{} {} {} beam {}",
                    k.0,
                    k.1,
                    k.2,
                    if k.3 { "on" } else { "off" }
                );
                s.label(label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            }
            chart
                .draw_series(pts.iter().map(|p| Circle::new(*p, 4, color.filled())))
                .map_err(|e| e.to_string())?;
        }
        if text {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    output::write_png(path, w, h, &buf)
}
