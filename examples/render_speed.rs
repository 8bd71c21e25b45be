//! Render speed without loading: `cargo run --release --example render_speed -- FILE.esvo
//! CAMERA.json... [--res WxH] [--repeat N]`. Loads the octree once, then renders every camera
//! `N` times (default 3) with each CPU backend, beam off and on, contours on, LOD 1 px (and,
//! with `--mesh MESH`, the mesh through the obvhs triangle baseline, same rays), the variants
//! taking turns camera by camera and repeat by repeat (so a changing load falls on all), and
//! prints the best frame time per camera summed over cameras as Mrays/s, and Mrays per second
//! of CPU time of all threads (from `/proc/self/task/*/schedstat` on Linux; steadier than wall
//! time when other work shares the cores). With `--json`, one JSON line per camera and
//! variant instead: the median and best frame wall and CPU seconds over the repeats, the
//! iterations per ray, the SIMD efficiency and the hit fraction (what
//! `scripts/embree-bench.sh` reads). Used to profile the
//! ray casters (`perf record ... --example render_speed`); `scripts/render-bench.sh` gives the
//! recorded figures through the command line.

use std::path::Path;

use esvo::octree::{self, file};
use esvo::render::{self, Backend, Camera, RenderOptions};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut files = Vec::new();
    let (mut w, mut h, mut repeat) = (1024u32, 768u32, 3usize);
    let mut only: Option<String> = None;
    let mut mesh: Option<String> = None;
    let mut json = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--res" => {
                let v = it.next().expect("--res WxH");
                let (a, b) = v.split_once('x').expect("--res WxH");
                (w, h) = (a.parse().expect("width"), b.parse().expect("height"));
            }
            "--repeat" => {
                repeat = it
                    .next()
                    .expect("--repeat N")
                    .parse::<usize>()
                    .expect("N")
                    .max(1)
            }
            "--only" => only = it.next().cloned(),
            "--mesh" => mesh = it.next().cloned(),
            "--json" => json = true,
            _ => files.push(a.clone()),
        }
    }
    let (file, cameras) = files.split_first().expect("FILE.esvo CAMERA.json...");
    let f = file::read(Path::new(file)).expect("read");
    let o = octree::layout(&f.tree, f.header.transform).expect("layout");
    octree::validate::validate(&o).expect("validate");
    let cams: Vec<Camera> = cameras
        .iter()
        .map(|c| Camera::from_json(Path::new(c)).expect("camera"))
        .collect();
    let mesh = mesh.map(|m| {
        let m = esvo::mesh::load(Path::new(&m), &Default::default()).expect("mesh");
        let scene = render::triangles::TriangleScene::new(&m).expect("triangles");
        (m, scene)
    });
    // Variants: the triangles (with --mesh) and each CPU backend, beam off and on.
    let mut names = Vec::new();
    if mesh.is_some() {
        names.push(("triangles".to_string(), None));
    }
    for backend in [Backend::CpuScalar, Backend::Cpu] {
        for beam in [false, true] {
            let name = format!(
                "{} {}",
                backend.name(),
                if beam { "beam" } else { "no-beam" }
            );
            if only.as_ref().is_some_and(|o| !name.starts_with(o.as_str())) {
                continue;
            }
            names.push((name, Some((backend, beam))));
        }
    }
    // Per variant: summed best wall and CPU seconds, last iterations per ray. Every repeat
    // renders each variant once, camera by camera, so that all variants see the same machine.
    let mut total = vec![(0.0f64, 0.0f64, 0.0f64); names.len()];
    for (ci, cam) in cams.iter().enumerate() {
        let mut best = vec![(f64::INFINITY, f64::INFINITY); names.len()];
        // Per variant: every repeat's (wall, CPU) seconds, and the last frame's SIMD efficiency
        // and hit fraction (its iterations per ray are in `total`).
        let mut samples = vec![Vec::new(); names.len()];
        let mut last = vec![(None, 0.0f64); names.len()];
        for _ in 0..repeat {
            for (k, (_, variant)) in names.iter().enumerate() {
                let c0 = render::process_cpu_seconds().unwrap_or(0.0);
                let seconds = match variant {
                    None => {
                        let (m, scene) = mesh.as_ref().expect("mesh");
                        let t0 = std::time::Instant::now();
                        render::triangles::render_triangles(
                            scene,
                            m,
                            cam,
                            &f.header.transform,
                            w,
                            h,
                        );
                        t0.elapsed().as_secs_f64()
                    }
                    Some((backend, beam)) => {
                        let opts = RenderOptions {
                            width: w,
                            height: h,
                            camera: *cam,
                            backend: *backend,
                            beam: *beam,
                            contours: true,
                            lod: 1.0,
                        };
                        let frame = render::render(&o, &opts);
                        total[k].2 = frame.counters.iterations as f64 / frame.counters.rays as f64;
                        let hits = frame.hits.iter().filter(|h| h.is_some()).count();
                        last[k] = (
                            frame.simd_efficiency,
                            hits as f64 / frame.hits.len().max(1) as f64,
                        );
                        frame.seconds
                    }
                };
                let cpu = render::process_cpu_seconds().unwrap_or(0.0) - c0;
                best[k] = (best[k].0.min(seconds), best[k].1.min(cpu));
                samples[k].push((seconds, cpu));
            }
        }
        if json {
            let median = |mut v: Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            for (k, (name, _)) in names.iter().enumerate() {
                let wall: Vec<f64> = samples[k].iter().map(|s| s.0).collect();
                let cpu: Vec<f64> = samples[k].iter().map(|s| s.1).collect();
                let line = serde_json::json!({
                    "camera": cameras[ci],
                    "variant": name,
                    "width": w,
                    "height": h,
                    "rays": w as u64 * h as u64,
                    "repeats": repeat,
                    "median_s": median(wall),
                    "best_s": best[k].0,
                    "median_cpu_s": median(cpu),
                    "best_cpu_s": best[k].1,
                    "iterations": total[k].2,
                    "simd_efficiency": last[k].0,
                    "hit_fraction": last[k].1,
                });
                println!("{line}");
            }
        }
        for (t, b) in total.iter_mut().zip(&best) {
            (t.0, t.1) = (t.0 + b.0, t.1 + b.1);
        }
    }
    if json {
        return;
    }
    let rays = (w * h) as f64 * cams.len() as f64;
    for ((name, variant), (wall, cpu, iterations)) in names.iter().zip(&total) {
        let it = if variant.is_some() {
            format!(", last iterations/ray {iterations:.1}")
        } else {
            String::new()
        };
        println!(
            "{name:20} {:7.2} Mrays/s {:7.2} Mrays/cpu-s ({wall:.3} s for {} frames{it})",
            rays / wall / 1e6,
            rays / cpu / 1e6,
            cams.len()
        );
    }
}
