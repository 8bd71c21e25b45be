//! GPU ray-casting speed of one octree, loaded and uploaded once per back end:
//! `cargo run --release --example gpu_bench -- FILE.esvo CAMERA.json... [--res WxH]...
//! [--backend vulkan|wgpu]... [--repeat N] [--device N|NAME]`.
//!
//! For each back end, resolution and beam setting (off, on) it renders every camera once to
//! warm up, then `--repeat` times (default 3), and prints one JSON line: the mean over the
//! cameras of the fastest repeat's kernel Mrays/s (timestamp queries; `null` without them) and
//! wall Mrays/s (the whole frame: setup, dispatches, read-back), the device, and whether the
//! device generated the rays. `scripts/gpu-bench.sh` runs it and makes the table.

use std::path::PathBuf;

use esvo::render::{load_octree, Backend, Camera, Tracer, TracerOptions};

fn main() -> Result<(), String> {
    let mut file = None;
    let mut cameras = Vec::new();
    let mut sizes = Vec::new();
    let mut backends = Vec::new();
    let (mut repeat, mut device) = (3usize, None);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |flag: &str| args.next().ok_or(format!("{flag}: expected a value"));
        match a.as_str() {
            "--res" => {
                let v = value("--res")?;
                let (w, h) = v
                    .split_once('x')
                    .and_then(|(w, h)| Some((w.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
                    .ok_or(format!("--res {v}: expected WIDTHxHEIGHT"))?;
                sizes.push((w, h));
            }
            "--backend" => backends.push(match value("--backend")?.as_str() {
                "vulkan" => Backend::Vulkan,
                "wgpu" => Backend::Wgpu,
                b => return Err(format!("--backend {b}: expected vulkan or wgpu")),
            }),
            "--repeat" => {
                repeat = value("--repeat")?
                    .parse()
                    .map_err(|_| "--repeat: expected a number".to_string())?;
            }
            "--device" => device = Some(value("--device")?),
            _ if file.is_none() => file = Some(PathBuf::from(a)),
            _ => cameras.push(Camera::from_json(std::path::Path::new(&a))?),
        }
    }
    let file = file.ok_or("usage: gpu_bench FILE.esvo CAMERA.json... [--res WxH]...")?;
    if cameras.is_empty() {
        return Err("no camera given".into());
    }
    if sizes.is_empty() {
        sizes.push((1024, 768));
    }
    if backends.is_empty() {
        backends = vec![Backend::Vulkan, Backend::Wgpu];
    }
    let o = load_octree(&file)?;
    for backend in backends {
        let opts = |beam| TracerOptions {
            backend,
            device: device.clone(),
            beam,
            ..Default::default()
        };
        let mut tracer = Tracer::new(&o, opts(false)).map_err(|e| e.to_string())?;
        let name = tracer.device().map(|d| d.name.clone()).unwrap_or_default();
        for &(w, h) in &sizes {
            for beam in [false, true] {
                tracer.set_options(opts(beam)).map_err(|e| e.to_string())?;
                let (mut kernel, mut wall, mut device_rays) = (Vec::new(), Vec::new(), false);
                for cam in &cameras {
                    tracer.render(&o, cam, w, h).map_err(|e| e.to_string())?;
                    let (mut k_best, mut w_best) = (None::<f64>, 0f64);
                    for _ in 0..repeat.max(1) {
                        let f = tracer.render(&o, cam, w, h).map_err(|e| e.to_string())?;
                        let rays = f.frame.counters.rays as f64;
                        if let Some(k) = f.kernel_seconds {
                            k_best = Some(k_best.map_or(rays / k, |b| b.max(rays / k)));
                        }
                        w_best = w_best.max(rays / f.frame.seconds);
                        device_rays = f.device_rays;
                    }
                    kernel.push(k_best);
                    wall.push(w_best);
                }
                let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64 / 1e6;
                let k: Option<Vec<f64>> = kernel.into_iter().collect();
                println!(
                    "{}",
                    serde_json::json!({
                        "file": file.display().to_string(),
                        "backend": backend.name(),
                        "width": w,
                        "height": h,
                        "beam": beam,
                        "cameras": cameras.len(),
                        "kernel_mrays_per_s": k.map(|k| mean(&k)),
                        "wall_mrays_per_s": mean(&wall),
                        "device": name,
                        "device_rays": device_rays,
                    })
                );
            }
        }
    }
    Ok(())
}
