//! A streamed camera path on Vulkan from a program that depends on the `esvo` crate:
//! `cargo run --release --example stream_path -- [FILE.esvo] [OUT_DIR]`.
//!
//! Without a file it makes one (a sphere of 8 levels in small slices, so that the path streams
//! them); it orbits the octree in 12 frames within a 2 MiB budget on the first Vulkan device
//! (lavapipe on a machine without a GPU), writes `OUT_DIR/frame-NN.png` (default: a temporary
//! folder) and prints the stream's figures. A missing Vulkan device is an error (exit 1).
//!
//! The whole sphere takes about 6 MiB resident, so within 2 MiB each frame replaces about a
//! hundred slices as the orbit turns (the loads and evictions it prints; BENCHMARKS.md,
//! "Streaming under faults").

use esvo::octree::file;
use esvo::render::{Backend, Camera, TracerOptions};
use esvo::shapes;
use esvo::stream::path::{render_path, Event, PathOptions, PathOutput, StreamedRenderer};

fn main() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let tmp = tempfile::tempdir().map_err(|e| e.to_string())?;
    let input = match args.next() {
        Some(f) => f.into(),
        None => {
            let tree = shapes::Builtin::Sphere.generate(shapes::ShapeOptions::new(8));
            let bytes = file::encode_with_slice_bytes(&tree, Default::default(), 8 << 10)
                .map_err(|e| e.to_string())?;
            let path = tmp.path().join("sphere.esvo");
            esvo::io::write_atomic(&path, &bytes).map_err(|e| e.to_string())?;
            path
        }
    };
    let out = args
        .next()
        .map_or_else(|| tmp.path().to_path_buf(), Into::into);

    // The library part: options, a streamed renderer, the path.
    let opts = PathOptions {
        budget_bytes: 2 << 20,
        tracer: TracerOptions {
            backend: Backend::Vulkan,
            ..Default::default()
        },
        ..PathOptions::new(320, 240)
    };
    let mut renderer = StreamedRenderer::open(&input, opts)?;
    let cameras = orbit(&Camera::framing(&renderer.transform()), 12);
    let frames = PathOutput::numbered(out.join("frame-%02d.png"), None)?;
    let report = render_path(&mut renderer, &cameras, &frames, &mut |e| {
        if let Event::Frame(f) = e {
            println!(
                "frame {:2}: {} hits, {} slices resident ({} loaded, {} evicted), {} KiB",
                f.frame,
                f.hits,
                f.slices_resident,
                f.slices_loaded,
                f.slices_evicted,
                f.resident_bytes >> 10
            );
        }
    })?;

    println!(
        "{} frames on {} in {:.2} s: {} slices loaded, {} evicted, peak {} KiB of {} KiB",
        report.frames,
        report.device.as_deref().unwrap_or("?"),
        report.seconds,
        report.slices_loaded,
        report.slices_evicted,
        report.resident_bytes >> 10,
        report.budget_bytes >> 10
    );
    if report.slices_loaded == 0 || report.per_frame.iter().flatten().any(|f| f.hits == 0) {
        return Err("the path streamed nothing or rendered an empty frame".into());
    }
    Ok(())
}

/// `n` cameras on a circle around `start`'s look-at point, at `start`'s distance and height.
fn orbit(start: &Camera, n: usize) -> Vec<Camera> {
    let [cx, _, cz] = start.look_at;
    let [ex, ey, ez] = start.eye;
    let r = ((ex - cx).powi(2) + (ez - cz).powi(2)).sqrt().max(1e-3);
    (0..n)
        .map(|i| {
            let a = i as f64 / n as f64 * std::f64::consts::TAU;
            Camera {
                eye: [cx + r * a.cos(), ey, cz + r * a.sin()],
                ..*start
            }
        })
        .collect()
}
