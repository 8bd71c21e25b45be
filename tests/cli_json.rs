//! Every `--json` object of the command line against the field list docs/CLI.md documents for
//! it: each key a command prints is documented in its section, and each field the section's
//! JSON paragraph names is printed.

mod common;

use std::collections::BTreeSet;
use std::path::Path;

use common::esvo;
use serde_json::Value;

/// The sections of docs/CLI.md: heading and body.
fn sections() -> Vec<(String, String)> {
    let doc =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/CLI.md")).unwrap();
    let mut out: Vec<(String, String)> = Vec::new();
    for line in doc.lines() {
        if line.starts_with("## ") || line.starts_with("### ") {
            out.push((line.to_string(), String::new()));
        } else if let Some(s) = out.last_mut() {
            s.1 += line;
            s.1 += "\n";
        }
    }
    out
}

/// The documented fields of the section whose heading contains `heading`: from its JSON
/// paragraphs (those that start with `JSON` or `Row fields`), every name in a code span,
/// `{a, b}` lists included, with `_p50` after `depth_error_mean` read as `depth_error_p50`.
/// Returns (all names, names that stand alone in a span: the top-level fields, names in `{...}`
/// spans: the fields of nested objects).
fn documented3(heading: &str) -> (BTreeSet<String>, BTreeSet<String>, BTreeSet<String>) {
    let all_sections = sections();
    let (_, body) = all_sections
        .iter()
        .find(|(h, _)| h.contains(heading))
        .unwrap_or_else(|| panic!("docs/CLI.md has no section {heading:?}"));
    let name = regex_lite_names;
    let (mut all, mut top, mut nested) = (BTreeSet::new(), BTreeSet::new(), BTreeSet::new());
    for para in body.split("\n\n") {
        let para = para.trim();
        if !(para.starts_with("JSON") || para.starts_with("Row fields")) {
            continue;
        }
        // Text and whether its names can be top-level fields: in a table, only the first
        // column's are (the others explain them).
        let mut parts: Vec<(String, bool)> = Vec::new();
        for line in para.lines() {
            match line.strip_prefix('|') {
                Some(row) => {
                    let (first, rest) = row.split_once('|').unwrap_or((row, ""));
                    parts.push((first.to_string(), true));
                    parts.push((rest.to_string(), false));
                }
                None => match parts.last_mut() {
                    Some((t, true)) => {
                        *t += " ";
                        *t += line;
                    }
                    _ => parts.push((line.to_string(), true)),
                },
            }
        }
        for (text, can_be_top) in parts {
            let mut prev = String::new();
            for (i, span) in text.split('`').enumerate() {
                if i % 2 == 0 {
                    continue;
                }
                let whole = is_name(span);
                // `{"devices": [...]}`: an object literal's key is a top-level field.
                if let Some(key) = span.strip_prefix("{\"").and_then(|r| r.split('"').next()) {
                    if can_be_top {
                        top.insert(key.to_string());
                    }
                }
                for n in name(span) {
                    let n = if let (Some(rest), Some(cut)) = (n.strip_prefix('_'), prev.rfind('_'))
                    {
                        format!("{}_{rest}", &prev[..cut])
                    } else {
                        n
                    };
                    if can_be_top && (whole || span.starts_with('_')) {
                        top.insert(n.clone());
                    }
                    if span.starts_with('{') {
                        nested.insert(n.clone());
                    }
                    all.insert(n.clone());
                    prev = n;
                }
            }
        }
    }
    for v in ["null", "true", "false"] {
        all.remove(v);
        top.remove(v);
    }
    assert!(
        !top.is_empty(),
        "no JSON fields documented under {heading:?}"
    );
    (all, top, nested)
}

/// [`documented3`] without the nested fields.
fn documented(heading: &str) -> (BTreeSet<String>, BTreeSet<String>) {
    let (all, top, _) = documented3(heading);
    (all, top)
}

fn is_name(s: &str) -> bool {
    let mut c = s.chars();
    c.next().is_some_and(|c| c.is_ascii_lowercase() || c == '_')
        && c.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-')
}

/// The identifiers in a code span (`{a, b-c}` gives `a`, `b-c`; quoted values are skipped).
fn regex_lite_names(span: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut quoted = false;
    let mut cur = String::new();
    let mut cur_quoted = false;
    for ch in span.chars().chain(std::iter::once(' ')) {
        if ch.is_ascii_alphanumeric() || ch == '_' || (ch == '-' && !cur.is_empty()) {
            if cur.is_empty() {
                cur_quoted = quoted;
            }
            cur.push(ch);
            continue;
        }
        if !cur.is_empty() {
            let keyish = cur.starts_with(|c: char| c.is_ascii_lowercase() || c == '_');
            // Quoted words are values (but see the object literal below).
            if keyish && !cur_quoted {
                out.push(std::mem::take(&mut cur));
            }
            cur.clear();
        }
        if ch == '"' {
            quoted = !quoted;
        }
    }
    // `{"devices": [...]}`: the quoted key of an object literal.
    if let Some(rest) = span.strip_prefix("{\"") {
        if let Some(k) = rest.split('"').next() {
            out.push(k.to_string());
        }
    }
    out
}

fn keys(v: &Value) -> BTreeSet<String> {
    v.as_object()
        .unwrap_or_else(|| panic!("expected a JSON object, got {v}"))
        .keys()
        .cloned()
        .collect()
}

/// Run `esvo ARGS --json` and parse its one object.
fn json(args: &[&str]) -> Value {
    let out = esvo(args);
    assert!(
        out.status.success(),
        "esvo {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("esvo {args:?}: not one JSON object: {e}"))
}

/// `v`'s keys are documented (in `all`) and every name of `required` is there.
fn check(what: &str, v: &Value, all: &BTreeSet<String>, required: &BTreeSet<String>) {
    let k = keys(v);
    let undocumented: Vec<_> = k.difference(all).collect();
    assert!(
        undocumented.is_empty(),
        "{what}: keys not in docs/CLI.md: {undocumented:?}"
    );
    let missing: Vec<_> = required.difference(&k).collect();
    assert!(
        missing.is_empty(),
        "{what}: documented keys missing: {missing:?}"
    );
}

fn set(names: &[&str]) -> BTreeSet<String> {
    names.iter().map(|s| s.to_string()).collect()
}

#[test]
fn the_doc_parser_reads_lists_suffixes_and_object_literals() {
    assert_eq!(
        regex_lite_names("{frame, output, per-x}"),
        ["frame", "output", "per-x"]
    );
    assert_eq!(regex_lite_names("\"triangles\""), Vec::<String>::new());
    assert_eq!(
        regex_lite_names("{\"devices\": [{index, name"),
        ["index", "name", "devices"]
    );
    let (all, top) = documented("`esvo diff");
    assert!(top.contains("depth_error_p50") && top.contains("depth_error_max"));
    assert!(all.contains("same_voxel"));
}

#[test]
fn every_json_object_has_the_documented_keys() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();

    // shape
    let sphere = p("sphere.esvo");
    let (all, top) = documented("`esvo shape");
    let v = json(&["shape", "sphere", "-o", &sphere, "--levels", "6", "--json"]);
    check("shape", &v, &all, &top);

    // inspect, with the slice list
    let (all, top) = documented("`esvo inspect");
    let v = json(&["inspect", &sphere, "--slices", "--json"]);
    check("inspect", &v, &all, &top);
    for entry in v["slice_list"].as_array().unwrap() {
        check("inspect slice_list", entry, &all, &BTreeSet::new());
    }
    for level in v["per_level"].as_array().unwrap() {
        check("inspect per_level", level, &all, &BTreeSet::new());
    }
    check(
        "inspect bytes_breakdown",
        &v["bytes_breakdown"],
        &all,
        &BTreeSet::new(),
    );
    check("inspect slices", &v["slices"], &all, &BTreeSet::new());

    // render on the CPU, both back ends
    let (rall, rtop) = documented("`esvo render FILE.esvo -o");
    let cpu_required: BTreeSet<String> = {
        // The first JSON paragraph: the CPU render's fields.
        let (_, body) = sections()
            .into_iter()
            .find(|(h, _)| h.contains("`esvo render FILE.esvo -o"))
            .unwrap();
        let para = body
            .split("\n\n")
            .find(|p| p.trim().starts_with("JSON fields"))
            .unwrap()
            .replace('\n', " ");
        para.split('`')
            .skip(1)
            .step_by(2)
            .filter(|s| is_name(s) && *s != "null")
            .map(String::from)
            .collect()
    };
    assert!(cpu_required.contains("simd_efficiency") && cpu_required.contains("supersample"));
    for backend in ["cpu", "cpu-scalar"] {
        let v = json(&[
            "render",
            &sphere,
            "-o",
            &p("cpu.png"),
            "--res",
            "64x48",
            "--backend",
            backend,
            "--json",
        ]);
        check(backend, &v, &rall, &cpu_required);
    }

    // render on Vulkan, where there is a device (under CI=true there must be one)
    let has_device = esvo::gpu_trace::list_devices().is_ok_and(|d| d.iter().any(|d| d.compute));
    assert!(
        has_device || std::env::var("CI").as_deref() != Ok("true"),
        "no Vulkan device under CI=true"
    );
    if has_device {
        let v = json(&[
            "render",
            &sphere,
            "-o",
            &p("vk.png"),
            "--res",
            "64x48",
            "--backend",
            "vulkan",
            "--json",
        ]);
        check("vulkan", &v, &rall, &rtop);
    } else {
        eprintln!("note: no Vulkan device; skipping the Vulkan render's keys");
    }

    // devices
    if has_device {
        let (all, top) = documented("`esvo devices");
        let v = json(&["devices", "--json"]);
        check("devices", &v, &all, &top);
        let (_, _, nested) = documented3("`esvo devices");
        for d in v["devices"].as_array().unwrap() {
            check("devices entry", d, &all, &(&nested - &top));
        }
        let (aall, atop, anested) = documented3("`esvo devices`: the wgpu adapters");
        let adapters = v["adapters"].as_array().expect("adapters");
        assert!(
            !adapters.is_empty(),
            "wgpu found no adapter beside a Vulkan device"
        );
        for d in adapters {
            check("adapters entry", d, &aall, &(&anested - &atop));
        }
    }

    // streamed: one view (the frame's fields merged), then a path (per_frame)
    let (sall, stop, frame_fields) = documented3("Streaming:");
    assert!(frame_fields.contains("render_seconds"), "{frame_fields:?}");
    let v = json(&[
        "render",
        &sphere,
        "-o",
        &p("s.png"),
        "--res",
        "64x48",
        "--memory-budget",
        "4MiB",
        "--json",
    ]);
    let single: BTreeSet<String> = stop.iter().filter(|k| *k != "per_frame").cloned().collect();
    check("streamed view", &v, &sall, &(&single | &frame_fields));
    let path = p("path.json");
    std::fs::write(
        &path,
        r#"{"keyframes": [{"eye": [1.5, 1.5, 3.0], "look_at": [1.5, 1.5, 1.5]}, {"eye": [3.0, 1.6, 1.5], "look_at": [1.5, 1.5, 1.5]}], "frames": 2}"#,
    )
    .unwrap();
    let frames = p("f%02d.png");
    let v = json(&[
        "render", &sphere, "-o", &frames, "--res", "64x48", "--path", &path, "--json",
    ]);
    check("streamed path", &v, &stop, &stop);
    for f in v["per_frame"].as_array().unwrap() {
        check("per_frame entry", f, &frame_fields, &frame_fields);
    }

    // build, then the triangle baseline of the same mesh
    let scene = esvo::demo::write_scene(&dir.path().join("scene")).unwrap();
    let scene = scene.to_str().unwrap();
    let (all, top) = documented("`esvo build");
    let built = p("scene.esvo");
    let v = json(&["build", scene, "-o", &built, "--levels", "5", "--json"]);
    check("build", &v, &all, &top);
    let (tall, ttop) = documented("the triangle baseline");
    // "and the voxel render's fields but `beam`, `beam_rays` and `capped`".
    let beam = set(&["beam", "beam_rays", "capped"]);
    let required = &(&ttop | &cpu_required) - &beam;
    let v = json(&[
        "render",
        scene,
        "-o",
        &p("tri.png"),
        "--res",
        "64x48",
        "--json",
    ]);
    check("triangles", &v, &(&tall | &rall), &required);

    // diff: a PNG pair and an aux pair
    let (all, top) = documented("`esvo diff");
    let (a_png, a_exr) = (p("a.png"), p("a.exr"));
    let (b_png, b_exr) = (p("b.png"), p("b.exr"));
    for (png, exr, backend) in [(&a_png, &a_exr, "cpu"), (&b_png, &b_exr, "cpu-scalar")] {
        let out = esvo(&[
            "render",
            &sphere,
            "-o",
            png,
            "--aux",
            exr,
            "--res",
            "64x48",
            "--backend",
            backend,
        ]);
        assert!(out.status.success());
    }
    let png_stats = set(&["width", "height", "flip_p50", "flip_p90", "flip_max"]);
    let v = json(&["diff", &a_png, &b_png, "--json"]);
    let always: BTreeSet<String> = set(common::DIFF_KEYS);
    assert!(always.is_subset(&top), "{top:?}");
    check("diff png", &v, &all, &(&always | &png_stats));
    let v = json(&["diff", &a_exr, &b_exr, "--json"]);
    check(
        "diff exr",
        &v,
        &all,
        &(&always | &set(&["depth_error_mean", "depth_error_max", "normal_error_p99"])),
    );

    // bench: one level, small frames, the CPU back ends
    let (all, top) = documented("`esvo bench");
    let v = json(&[
        "bench",
        scene,
        "--levels",
        "4",
        "--res",
        "32x24",
        "--repeat",
        "1",
        "--no-vulkan",
        "-o",
        &p("bench"),
        "--json",
    ]);
    let files = set(&["output", "csv", "json", "plot", "rows"]);
    check("bench", &v, &all, &files);
    for row in v["rows"].as_array().unwrap() {
        check("bench row", row, &all, &(&top - &files));
    }

    // demo
    let (all, top) = documented("`esvo demo");
    let v = json(&["demo", "-o", &p("demo"), "--json"]);
    check("demo", &v, &all, &top);
    check(
        "demo mrays_per_s",
        &v["mrays_per_s"],
        &all,
        &set(&["cpu", "cpu-scalar", "triangles"]),
    );
}

/// `esvo view --json` (in a window under Xvfb: `common::esvo_in_window`).
#[test]
fn the_viewers_json_has_the_documented_keys() {
    let dir = tempfile::tempdir().unwrap();
    let file = common::stream_sphere_file(dir.path());
    let shot = dir.path().join("shot.png");
    let Some(out) = common::esvo_in_window(&[
        "view",
        file.to_str().unwrap(),
        "--res",
        "64x48",
        "--frames",
        "2",
        "--screenshot",
        shot.to_str().unwrap(),
        "--json",
    ]) else {
        return;
    };
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    let (all, top, nested) = documented3("`esvo view FILE.esvo");
    check("view", &v, &all, &top);
    check("view camera", &v["camera"], &nested, &nested);
}
