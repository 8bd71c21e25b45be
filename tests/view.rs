//! `esvo view` in a window under Xvfb (lavapipe presents to it): the screenshot after N frames
//! equals `esvo render --backend wgpu` of the same camera, byte for byte, for fixed and random
//! cameras of a streamed file; a scripted input sequence moves the camera as docs/VIEWER.md
//! documents (keys fly at the speed for the fixed time steps, drags turn by 0.25 degrees a
//! pixel), the C and P keys write their files; real X events (xdotool: a key held, a mouse drag,
//! keys pressed) move the camera through the window's own event handling, and Escape quits; bad
//! input is an error with exit code 2. Without `xvfb-run` or `xdotool` the tests say so and pass
//! outside CI; under CI=true that is an error.

mod common;

use std::path::Path;
use std::process::Output;

use esvo::render::Camera;
use glam::DVec3;

fn ok(o: &Output) -> serde_json::Value {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let line = String::from_utf8_lossy(&o.stdout);
    let line = line.lines().last().expect("a report");
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"))
}

/// The camera at (0, 0, 5) looking at the origin (down -z), y up, 60 degrees.
fn camera_at_z5() -> Camera {
    Camera {
        eye: [0.0, 0.0, 5.0],
        look_at: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov: 60.0,
    }
}

fn write_camera(p: &Path, c: &Camera) {
    std::fs::write(p, serde_json::to_string(c).unwrap()).unwrap();
}

#[test]
fn the_screenshot_is_the_wgpu_render_of_the_same_camera() {
    let dir = tempfile::tempdir().unwrap();
    let file = common::stream_sphere_file(dir.path());
    let f = file.to_str().unwrap();
    let t = esvo::octree::transform::Transform {
        min: [-1.0, -1.0, -1.0],
        size: 2.0,
    };
    let mut cams = common::gpu_cameras(&t);
    let mut rng = common::Rng(0x5EED_0018);
    let mut r = |lo: f64, hi: f64| f64::from(rng.range(lo as f32, hi as f32));
    for _ in 0..2 {
        let eye = DVec3::new(r(-3.0, 3.0), r(-3.0, 3.0), r(1.5, 4.0));
        let at = DVec3::new(r(-0.3, 0.3), r(-0.3, 0.3), r(-0.3, 0.3));
        cams.push(Camera {
            eye: eye.to_array(),
            look_at: at.to_array(),
            up: [0.0, 1.0, 0.0],
            fov: r(30.0, 80.0),
        });
    }
    for (i, c) in cams.iter().enumerate() {
        let cam = dir.path().join(format!("c{i}.json"));
        write_camera(&cam, c);
        let shot = dir.path().join(format!("shot{i}.png"));
        let refp = dir.path().join(format!("ref{i}.png"));
        // Updates without a time limit: every needed slice is resident by the last frame.
        let Some(o) = common::esvo_in_window(&[
            "view",
            f,
            "--camera",
            cam.to_str().unwrap(),
            "--res",
            "200x150",
            "--frames",
            "3",
            "--update-ms",
            "60000",
            "--screenshot",
            shot.to_str().unwrap(),
            "--json",
        ]) else {
            return;
        };
        let report = ok(&o);
        assert_eq!(report["frames"], 3);
        assert_eq!(report["backend"], "wgpu");
        assert_eq!(report["width"], 200);
        // One device for tracer and window; the image came to the host for the screenshot
        // alone (the other frames brought back their 24 bytes of counters).
        assert_eq!(report["shared_device"], true, "{report}");
        assert_eq!(report["wgpu_devices"], 1, "{report}");
        assert_eq!(report["image_readbacks"], 1, "{report}");
        assert_eq!(report["host_uploads"], 0, "{report}");
        assert_eq!(
            report["readback_bytes"],
            3 * 24 + 200 * 150 * 12,
            "{report}"
        );
        let r = common::esvo(&[
            "render",
            f,
            "--camera",
            cam.to_str().unwrap(),
            "--res",
            "200x150",
            "--backend",
            "wgpu",
            "-o",
            refp.to_str().unwrap(),
        ]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        assert_eq!(
            std::fs::read(&shot).unwrap(),
            std::fs::read(&refp).unwrap(),
            "camera {i}: the viewer's frame differs from esvo render --backend wgpu"
        );
    }
}

/// With `--backend wgpu` the tracer traces on the window's device and the window draws the
/// image from the tracer's buffer: no frame's image reaches the host but a screenshot's (the P
/// key's here), and only one wgpu device is opened. With `--backend vulkan` the frames go
/// through the host as before (uploaded to the window's own device).
#[test]
fn the_wgpu_viewer_keeps_its_frames_on_one_device() {
    let dir = tempfile::tempdir().unwrap();
    let file = common::stream_sphere_file(dir.path());
    let f = file.to_str().unwrap();
    let script = dir.path().join("p.json");
    std::fs::write(&script, r#"[{"frame": 2, "key": "P"}]"#).unwrap();
    let run = |backend: &str, extra: &[&str]| {
        let mut args = vec![
            "view",
            f,
            "--res",
            "160x120",
            "--frames",
            "5",
            "--backend",
            backend,
            "--save-dir",
        ];
        args.push(dir.path().to_str().unwrap());
        args.extend_from_slice(extra);
        args.push("--json");
        common::esvo_in_window(&args).map(|o| ok(&o))
    };
    let Some(plain) = run("wgpu", &[]) else {
        return;
    };
    assert_eq!(plain["shared_device"], true, "{plain}");
    assert_eq!(plain["wgpu_devices"], 1, "{plain}");
    assert_eq!(plain["image_readbacks"], 0, "{plain}");
    assert_eq!(plain["host_uploads"], 0, "{plain}");
    assert_eq!(plain["readback_bytes"], 5 * 24, "{plain}");
    let shot = run("wgpu", &["--input", script.to_str().unwrap()]).unwrap();
    assert_eq!(shot["image_readbacks"], 1, "{shot}");
    assert_eq!(shot["host_uploads"], 0, "{shot}");
    assert_eq!(shot["readback_bytes"], 5 * 24 + 160 * 120 * 12, "{shot}");
    assert_eq!(shot["saved"].as_array().map(Vec::len), Some(1), "{shot}");
    // The blur needs the hits on the host: those frames are uploaded.
    let blur = run("wgpu", &["--blur"]).unwrap();
    assert_eq!(blur["host_uploads"], 5, "{blur}");
    assert_eq!(blur["image_readbacks"], 5, "{blur}");
    if !esvo::gpu_trace::list_devices()
        .unwrap_or_default()
        .is_empty()
    {
        let vk = run("vulkan", &[]).unwrap();
        assert_eq!(vk["shared_device"], false, "{vk}");
        assert_eq!(vk["wgpu_devices"], 1, "{vk}");
        assert_eq!(vk["host_uploads"], 5, "{vk}");
        assert_eq!(vk["image_readbacks"], 5, "{vk}");
    }
}

#[test]
fn scripted_input_moves_the_camera_as_documented() {
    let dir = tempfile::tempdir().unwrap();
    let file = common::stream_sphere_file(dir.path());
    let start = camera_at_z5();
    let cam = dir.path().join("start.json");
    write_camera(&cam, &start);
    // W held for frames 0..30 (30 steps of 1/60 s at 2 units/s: 1 unit towards -z), then a
    // drag of 360 pixels right (90 degrees: looking towards +x), D held for frames 30..45
    // (0.5 units along the new right, +z), two wheel notches up (speed x 1.5625) with E held
    // for frames 45..50 (5 steps at 3.125 units/s: 0.2604 up); C saves the camera at frame
    // 50 (after that frame's step), P a screenshot.
    let script = r#"[
        {"frame": 0, "key": "W"},
        {"frame": 30, "key": "W", "down": false},
        {"frame": 30, "drag": [360, 0]},
        {"frame": 30, "key": "D"},
        {"frame": 45, "key": "D", "down": false},
        {"frame": 45, "wheel": 2},
        {"frame": 45, "key": "E"},
        {"frame": 50, "key": "E", "down": false},
        {"frame": 50, "key": "C"},
        {"frame": 50, "key": "P"},
        {"frame": 50, "key": "2"}
    ]"#;
    let input = dir.path().join("input.json");
    std::fs::write(&input, script).unwrap();
    let save = dir.path().join("saved");
    std::fs::create_dir(&save).unwrap();
    let Some(o) = common::esvo_in_window(&[
        "view",
        file.to_str().unwrap(),
        "--camera",
        cam.to_str().unwrap(),
        "--res",
        "64x48",
        "--frames",
        "52",
        "--speed",
        "2",
        "--input",
        input.to_str().unwrap(),
        "--save-dir",
        save.to_str().unwrap(),
        "--json",
    ]) else {
        return;
    };
    let report = ok(&o);
    let v = |x: &serde_json::Value| -> DVec3 {
        DVec3::new(
            x[0].as_f64().unwrap(),
            x[1].as_f64().unwrap(),
            x[2].as_f64().unwrap(),
        )
    };
    let eye = v(&report["camera"]["eye"]);
    let expect = DVec3::new(0.0, 2.0 * 1.5625 * 5.0 / 60.0, 4.0 + 0.5);
    assert!(
        (eye - expect).length() < 1e-9,
        "eye {eye:?}, expected {expect:?}"
    );
    let dir_now = (v(&report["camera"]["look_at"]) - eye).normalize();
    assert!(
        (dir_now - DVec3::X).length() < 1e-9,
        "view direction {dir_now:?}"
    );
    // The saved camera is the camera then (frame 50's, before the last two steps, which do not
    // move: no key is held) and `esvo render --camera` takes it.
    let saved = save.join("camera-000.json");
    let c = Camera::from_json(&saved).unwrap();
    assert!((DVec3::from_array(c.eye) - eye).length() < 1e-9);
    let shot = save.join("screenshot-001.png");
    let img = image::open(&shot).unwrap();
    assert_eq!((img.width(), img.height()), (64, 48));
    let saved_list = report["saved"].as_array().unwrap();
    assert_eq!(saved_list.len(), 2, "{report}");
}

#[test]
fn bad_input_is_an_error_with_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    let bad_script = dir.path().join("bad.json");
    std::fs::write(&bad_script, r#"[{"frame": 0, "key": "F13"}]"#).unwrap();
    let file = common::stream_sphere_file(dir.path());
    // These fail before a window opens.
    for (args, what) in [
        (
            vec!["view", "missing.esvo", "--frames", "1"],
            "missing.esvo",
        ),
        (
            vec![
                "view",
                file.to_str().unwrap(),
                "--input",
                bad_script.to_str().unwrap(),
            ],
            "bad.json",
        ),
        (
            vec!["view", file.to_str().unwrap(), "--memory-budget", "lots"],
            "--memory-budget",
        ),
        (
            vec!["view", file.to_str().unwrap(), "--frames", "0"],
            "--frames 0",
        ),
    ] {
        let o = common::esvo(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(what), "{args:?}: {err}");
    }
}

#[test]
fn a_mesh_is_built_first_and_viewed() {
    let dir = tempfile::tempdir().unwrap();
    let (v, t) = common::icosphere(3, DVec3::ZERO, 1.0);
    let mut obj = String::new();
    for p in &v {
        obj += &format!("v {} {} {}\n", p.x, p.y, p.z);
    }
    for f in &t {
        obj += &format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1);
    }
    let mesh = dir.path().join("ball.obj");
    std::fs::write(&mesh, obj).unwrap();
    let m = mesh.to_str().unwrap();
    let shot = dir.path().join("shot.png");
    let Some(o) = common::esvo_in_window(&[
        "view",
        m,
        "--levels",
        "7",
        "--res",
        "96x72",
        "--frames",
        "2",
        "--update-ms",
        "60000",
        "--screenshot",
        shot.to_str().unwrap(),
        "--json",
    ]) else {
        return;
    };
    ok(&o);
    // The same as building it and rendering the file.
    let built = dir.path().join("ball.esvo");
    let b = common::esvo(&["build", m, "-o", built.to_str().unwrap(), "--levels", "7"]);
    assert!(b.status.success(), "{}", String::from_utf8_lossy(&b.stderr));
    let refp = dir.path().join("ref.png");
    let r = common::esvo(&[
        "render",
        built.to_str().unwrap(),
        "--res",
        "96x72",
        "--backend",
        "wgpu",
        "-o",
        refp.to_str().unwrap(),
    ]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(std::fs::read(&shot).unwrap(), std::fs::read(&refp).unwrap());
    // A mesh without --levels, and --levels with an .esvo file, are errors.
    let o = common::esvo(&["view", m, "--frames", "1"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--levels"));
    let o = common::esvo(&["view", built.to_str().unwrap(), "--levels", "5"]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn x_events_sent_to_the_window_fly_turn_save_and_quit() {
    // Real input through the X server (XTEST events from xdotool, not the --input script): W held
    // for half a second, C (save the camera), a drag of 40 pixels right with the left button
    // held, C again, Escape. The frames step by their real time, so the distance flown is not
    // exact; the turn is (0.25 degrees a pixel: 10 degrees).
    if !common::tool_found("xdotool", "xdotool") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let file = common::root().join("fixtures/sphere-10.esvo");
    let start = camera_at_z5();
    let cam = dir.path().join("start.json");
    write_camera(&cam, &start);
    let script = dir.path().join("events.sh");
    std::fs::write(
        &script,
        r#"#!/bin/bash
# $1 esvo, $2 the octree, $3 the camera, $4 the save folder; the report goes to stdout.
"$1" view "$2" --camera "$3" --res 64x48 --speed 2 --save-dir "$4" --json &
pid=$!
win=$(timeout 60 xdotool search --sync --pid $pid | head -1)
[ -n "$win" ] || { echo "no window" >&2; kill $pid; exit 3; }
# The first frame has been drawn when the title shows its time (a wgpu tracer is made on the
# window's device once the window exists, so the window comes up before the first frame).
for i in $(seq 600); do
    case "$(xdotool getwindowname "$win")" in "esvo view: "*) break;; esac
    sleep 0.1
done
xdotool windowfocus --sync "$win"
xdotool mousemove --window "$win" 32 24
sleep 0.5
xdotool keydown w; sleep 0.5; xdotool keyup w
sleep 0.5
xdotool key c
sleep 0.5
xdotool mousedown 1 mousemove_relative --sync 40 0 mouseup 1
sleep 0.5
xdotool key c
sleep 0.5
xdotool key Escape
wait $pid
"#,
    )
    .unwrap();
    let save = dir.path().join("saved");
    std::fs::create_dir(&save).unwrap();
    let Some(o) = common::in_xvfb(&[
        "bash",
        script.to_str().unwrap(),
        env!("CARGO_BIN_EXE_esvo"),
        file.to_str().unwrap(),
        cam.to_str().unwrap(),
        save.to_str().unwrap(),
    ]) else {
        return;
    };
    let report = ok(&o);
    let flown = Camera::from_json(&save.join("camera-000.json")).unwrap();
    let turned = Camera::from_json(&save.join("camera-001.json")).unwrap();
    let eye = DVec3::from_array(flown.eye);
    // Forward is -z: only z changed, by about 2 units/s for the half second W was down.
    assert_eq!((eye.x, eye.y), (0.0, 0.0), "{flown:?}");
    let moved = 5.0 - eye.z;
    assert!(moved > 0.05 && moved < 3.0, "flew {moved} units: {flown:?}");
    let dir_of = |c: &Camera| (DVec3::from_array(c.look_at) - DVec3::from_array(c.eye)).normalize();
    assert!((dir_of(&flown) - DVec3::NEG_Z).length() < 1e-9, "{flown:?}");
    // The drag turned the view 10 degrees to the right and did not move the eye.
    assert_eq!(turned.eye, flown.eye);
    let a = 10f64.to_radians();
    let expect = DVec3::new(a.sin(), 0.0, -a.cos());
    assert!(
        (dir_of(&turned) - expect).length() < 1e-6,
        "view direction {:?}, expected {expect:?}",
        dir_of(&turned)
    );
    // Escape ended the run with the report of the camera then.
    let r = &report["camera"]["eye"];
    assert_eq!(
        [r[0].as_f64(), r[1].as_f64(), r[2].as_f64()],
        turned.eye.map(Some)
    );
    assert_eq!(report["saved"].as_array().unwrap().len(), 2, "{report}");
    assert!(report["frames"].as_u64().unwrap() > 10, "{report}");
}
