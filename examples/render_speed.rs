//! Render speed without loading: `cargo run --release --example render_speed -- FILE.esvo
//! CAMERA.json... [--res WxH] [--repeat N]`. Loads the octree once, then renders every camera
//! `N` times (default 3) with each CPU backend, beam off and on, contours on, LOD 1 px (and,
//! with `--mesh MESH`, the mesh through the obvhs triangle baseline, same rays), and
//! prints the best frame time per camera summed over cameras as Mrays/s, and Mrays per second
//! of CPU time of all threads (from `/proc/self/task/*/schedstat` on Linux; steadier than wall
//! time when other work shares the cores). Used to profile the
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
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--res" => {
                let v = it.next().expect("--res WxH");
                let (a, b) = v.split_once('x').expect("--res WxH");
                (w, h) = (a.parse().expect("width"), b.parse().expect("height"));
            }
            "--repeat" => repeat = it.next().expect("--repeat N").parse().expect("N"),
            "--only" => only = it.next().cloned(),
            "--mesh" => mesh = it.next().cloned(),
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
    if let Some(m) = &mesh {
        let m = esvo::mesh::load(Path::new(m), &Default::default()).expect("mesh");
        let scene = render::triangles::TriangleScene::new(&m).expect("triangles");
        let (mut total, mut total_cpu) = (0.0, 0.0);
        for cam in &cams {
            let (mut best, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
            for _ in 0..repeat {
                let c0 = render::process_cpu_seconds().unwrap_or(0.0);
                let t0 = std::time::Instant::now();
                render::triangles::render_triangles(&scene, &m, cam, &f.header.transform, w, h);
                best = best.min(t0.elapsed().as_secs_f64());
                best_cpu = best_cpu.min(render::process_cpu_seconds().unwrap_or(0.0) - c0);
            }
            total += best;
            total_cpu += best_cpu;
        }
        let rays = (w * h) as f64 * cams.len() as f64;
        println!(
            "{:20} {:7.2} Mrays/s {:7.2} Mrays/cpu-s ({:.3} s for {} frames)",
            "triangles",
            rays / total / 1e6,
            rays / total_cpu / 1e6,
            total,
            cams.len()
        );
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
            let mut total = 0.0;
            let mut total_cpu = 0.0;
            let mut iterations = 0.0;
            for cam in &cams {
                let opts = RenderOptions {
                    width: w,
                    height: h,
                    camera: *cam,
                    backend,
                    beam,
                    contours: true,
                    lod: 1.0,
                };
                let mut best = f64::INFINITY;
                let mut best_cpu = f64::INFINITY;
                for _ in 0..repeat {
                    let c0 = render::process_cpu_seconds().unwrap_or(0.0);
                    let frame = render::render(&o, &opts);
                    best_cpu = best_cpu.min(render::process_cpu_seconds().unwrap_or(0.0) - c0);
                    best = best.min(frame.seconds);
                    iterations = frame.counters.iterations as f64 / frame.counters.rays as f64;
                }
                total += best;
                total_cpu += best_cpu;
            }
            let rays = (w * h) as f64 * cams.len() as f64;
            println!(
                "{name:20} {:7.2} Mrays/s {:7.2} Mrays/cpu-s ({:.3} s for {} frames, last iterations/ray {iterations:.1})",
                rays / total / 1e6,
                rays / total_cpu / 1e6,
                total,
                cams.len()
            );
        }
    }
}
