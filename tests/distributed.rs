//! Sharded builds (docs/DISTRIBUTED.md): the plan, the shards and the merge run as separate
//! processes give the bytes of one `esvo build`; missing, stale and damaged parts are clear
//! errors; the Slurm script on a real single-node Slurm; the Kubernetes example parses.

mod common;
use common::{esvo, scenes};
use std::path::{Path, PathBuf};
use std::process::Output;

use glam::DVec3;

fn ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what}: {}\n{}",
        String::from_utf8_lossy(&o.stderr),
        String::from_utf8_lossy(&o.stdout)
    );
}

fn json(o: &Output) -> serde_json::Value {
    serde_json::from_slice(&o.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Two overlapping icospheres in three colours (the attribute test matters) and a sheet with a
/// boundary, as OBJ.
fn generated_mesh(dir: &Path) -> PathBuf {
    std::fs::write(
        dir.join("g.mtl"),
        "newmtl r\nKd 0.8 0.1 0.1\nnewmtl g\nKd 0.1 0.7 0.2\nnewmtl b\nKd 0.2 0.3 0.9\n",
    )
    .unwrap();
    let mut s = String::from("mtllib g.mtl\n");
    let mut base = 1;
    for (centre, radius) in [(DVec3::ZERO, 1.0), (DVec3::new(0.9, 0.4, -0.3), 0.6)] {
        let (v, f) = common::icosphere(4, centre, radius);
        for p in &v {
            s += &format!("v {} {} {}\n", p.x, p.y, p.z);
        }
        for t in &f {
            let c = (v[t[0]] + v[t[1]] + v[t[2]]) / 3.0 - centre;
            let m = ["r", "g", "b"][((c.x * 3.0).floor() as i64).rem_euclid(3) as usize];
            s += &format!(
                "usemtl {m}\nf {} {} {}\n",
                t[0] + base,
                t[1] + base,
                t[2] + base
            );
        }
        base += v.len();
    }
    s += &format!(
        "v -1.2 -1.1 -1\nv 1.2 -1.1 -1\nv 1.2 -1.1 1.3\nv -1.2 -1.1 1.3\nusemtl g\nf {} {} {}\nf {} {} {}\n",
        base,
        base + 1,
        base + 2,
        base,
        base + 2,
        base + 3
    );
    let path = dir.join("g.obj");
    std::fs::write(&path, s).unwrap();
    path
}

fn single(mesh: &Path, out: &Path, levels: u32) -> Vec<u8> {
    let o = esvo(&[
        "build",
        s(mesh),
        "-o",
        s(out),
        "--levels",
        &levels.to_string(),
    ]);
    ok(&o, "single build");
    std::fs::read(out).unwrap()
}

fn plan(mesh: &Path, dir: &Path, levels: u32, k: u32) -> serde_json::Value {
    let o = esvo(&[
        "build",
        s(mesh),
        "--levels",
        &levels.to_string(),
        "--plan",
        s(dir),
        "--shards",
        &k.to_string(),
        "--json",
    ]);
    ok(&o, "plan");
    json(&o)
}

fn shard(dir: &Path, i: u32, k: u32) -> Output {
    esvo(&[
        "build",
        "--plan",
        s(dir),
        "--shard",
        &format!("{i}/{k}"),
        "--json",
    ])
}

fn merge(dir: &Path, out: &Path) -> Output {
    esvo(&["build", "--plan", s(dir), "--merge", "-o", s(out), "--json"])
}

fn tris(dir: &Path, i: u32, k: u32) -> PathBuf {
    dir.join(format!("shard-{i:04}-of-{k:04}.tris"))
}

fn shard_fails(dir: &Path, i: u32, k: u32, name: &str, what: &str) {
    let o = shard(dir, i, k);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(name) && err.contains(what), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

fn part(dir: &Path, i: u32, k: u32) -> PathBuf {
    dir.join(format!("shard-{i:04}-of-{k:04}.part"))
}

/// Plan, shards in a scrambled order (the first twice), merge: the bytes of `want`.
fn sharded_matches(mesh: &Path, dir: &Path, levels: u32, k: u32, want: &[u8]) {
    let p = plan(mesh, dir, levels, k);
    assert_eq!(p["shards"], k);
    let planned = p["planned_slices"].as_u64().unwrap();
    let mut order: Vec<u32> = (0..k).rev().collect();
    order.rotate_left(k as usize / 2);
    order.push(order[0]);
    let mut slices = 0;
    for &i in &order {
        let o = shard(dir, i, k);
        ok(&o, &format!("shard {i}/{k}"));
        let r = json(&o);
        assert_eq!(r["shard"], i);
        assert!(r["peak_rss_bytes"].as_u64().unwrap() > 0);
        assert_eq!(r["triangles"], p["shard_triangles"][i as usize]);
        if i != order[0] || slices == 0 {
            slices += r["planned_slices"].as_u64().unwrap();
        }
    }
    assert_eq!(slices, planned, "every planned slice in one shard");
    // Each shard reads a region's triangles: together about the mesh, not K times it.
    let subsets: u64 = p["shard_triangles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_u64().unwrap())
        .sum();
    let all = p["triangles"].as_u64().unwrap();
    assert!(
        subsets <= all + all * (k as u64 - 1) / 2,
        "K = {k}: {subsets} of {all}"
    );
    if k > 1 {
        let largest = p["shard_triangles"].as_array().unwrap().iter();
        let largest = largest.map(|t| t.as_u64().unwrap()).max().unwrap();
        assert!(largest < all, "K = {k}: a shard reads every triangle");
    }
    let out = dir.join("merged.esvo");
    let o = merge(dir, &out);
    ok(&o, "merge");
    let r = json(&o);
    assert_eq!(r["shards"], k);
    assert!(
        std::fs::read(&out).unwrap() == want,
        "K = {k}: the merged file differs from the single build"
    );
}

#[test]
fn sharded_builds_give_the_single_build_bytes_on_a_generated_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = generated_mesh(dir.path());
    let levels = 11;
    let want = single(&mesh, &dir.path().join("single.esvo"), levels);
    for k in [1, 2, 3, 7] {
        let d = dir.path().join(format!("plan{k}"));
        sharded_matches(&mesh, &d, levels, k, &want);
        if k == 7 {
            // Enough planned slices that every shard has work, balanced by the estimate.
            let p = plan(&mesh, &d, levels, k);
            let counts: Vec<u64> = p["shard_slices"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap())
                .collect();
            assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
            assert!(p["imbalance"].as_f64().unwrap() < 1.5, "{p}");
        }
    }
}

/// A sphere of 5,120 triangles, a sheet, and a dense cluster: a small sphere of 81,920
/// triangles (about 20 to a voxel of level 10), much of the mesh in little surface, as the
/// chairs of CONFERENCE are.
fn clustered_mesh(dir: &Path) -> (PathBuf, u64) {
    let mut s = String::new();
    let mut base = 1;
    let mut cluster = 0;
    for (subdiv, centre, radius) in [(4, DVec3::ZERO, 1.0), (6, DVec3::new(0.5, 0.6, 0.55), 0.03)] {
        let (v, f) = common::icosphere(subdiv, centre, radius);
        for p in &v {
            s += &format!("v {} {} {}\n", p.x, p.y, p.z);
        }
        for t in &f {
            s += &format!("f {} {} {}\n", t[0] + base, t[1] + base, t[2] + base);
        }
        base += v.len();
        cluster = f.len() as u64;
    }
    s += &format!(
        "v -1.2 -1.1 -1\nv 1.2 -1.1 -1\nv 1.2 -1.1 1.3\nf {} {} {}\n",
        base,
        base + 1,
        base + 2
    );
    let path = dir.join("cluster.obj");
    std::fs::write(&path, s).unwrap();
    (path, cluster)
}

#[test]
fn a_dense_cluster_of_triangles_is_cut_and_spread_over_shards() {
    let dir = tempfile::tempdir().unwrap();
    let (mesh, cluster) = clustered_mesh(dir.path());
    let levels = 10;
    let want = single(&mesh, &dir.path().join("single.esvo"), levels);
    let bound = esvo::build::build_slice::MAX_PIECES as u64;
    assert!(cluster > 2 * bound);
    let mut largest = Vec::new();
    for k in [2, 8] {
        let d = dir.path().join(format!("plan{k}"));
        sharded_matches(&mesh, &d, levels, k, &want);
        // No planned slice holds more than a slice may (the cluster's sibling group, which
        // holds it all, the plan builds; its children the builder cuts by their pieces).
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.join("manifest.json")).unwrap()).unwrap();
        for sh in m["shards"].as_array().unwrap() {
            for p in sh["slices"].as_array().unwrap() {
                assert!(p["triangles"].as_u64().unwrap() <= bound, "K = {k}: {p}");
            }
        }
        // The shards share the cluster's triangles.
        let p = plan(&mesh, &d, levels, k);
        let tris = p["shard_triangles"].as_array().unwrap().iter();
        largest.push(tris.map(|t| t.as_u64().unwrap()).max().unwrap());
    }
    assert!(largest[1] < cluster, "K = 8: a shard holds {}", largest[1]);
    assert!(
        largest[1] < largest[0],
        "largest shard's triangles {largest:?}"
    );
}

#[test]
fn the_paper_scene_builds_sharded_to_the_same_bytes() {
    let Some(scenes) = scenes() else { return };
    let mesh = scenes.join("sibenik/sibenik.obj");
    let dir = tempfile::tempdir().unwrap();
    // Level 11: since colour refines on every texel inside a voxel, SIBENIK's textured walls
    // make level 12 about 40 million voxels (a few minutes a build here, five builds).
    let levels = 11;
    let want = single(&mesh, &dir.path().join("single.esvo"), levels);
    for k in [1, 2, 3, 7] {
        sharded_matches(
            &mesh,
            &dir.path().join(format!("plan{k}")),
            levels,
            k,
            &want,
        );
    }
}

/// The merge fails with exit 2 and a message naming `name` and saying `what`.
fn merge_fails(dir: &Path, name: &str, what: &str) {
    let o = merge(dir, &dir.join("never.esvo"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains(name) && err.contains(what), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!dir.join("never.esvo").exists());
}

#[test]
fn missing_stale_damaged_and_killed_shards_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mesh = generated_mesh(dir.path());
    let levels = 11;
    let want = single(&mesh, &dir.path().join("single.esvo"), levels);
    let d = dir.path().join("plan");
    let k = 3;
    plan(&mesh, &d, levels, k);
    ok(&shard(&d, 0, k), "shard 0");
    ok(&shard(&d, 2, k), "shard 2");
    merge_fails(&d, "shard-0001-of-0003.part", "missing");

    // Shard 1 killed while it writes: nothing the merge would take, and a rerun completes.
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
        .args(["build", "--plan", s(&d), "--shard", "1/3"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    let writing = || {
        std::fs::read_dir(&d).unwrap().any(|e| {
            let e = e.unwrap();
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with(".shard-0001-of-0003.part.") && e.metadata().unwrap().len() > 28
        })
    };
    while !writing() && started.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    assert!(writing(), "shard 1 did not start writing");
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!part(&d, 1, k).exists(), "a killed shard left its part");
    merge_fails(&d, "shard-0001-of-0003.part", "missing");
    ok(&shard(&d, 1, k), "shard 1 rerun");
    let out = d.join("merged.esvo");
    ok(&merge(&d, &out), "merge");
    assert!(std::fs::read(&out).unwrap() == want);

    // A damaged part: a flipped byte in a fragment, a truncated file, a wrong header.
    let p0 = part(&d, 0, k);
    let good = std::fs::read(&p0).unwrap();
    let mut bad = good.clone();
    bad[good.len() / 2] ^= 0x10;
    std::fs::write(&p0, &bad).unwrap();
    merge_fails(&d, "shard-0000-of-0003.part", "corrupt");
    std::fs::write(&p0, &good[..good.len() - 7]).unwrap();
    merge_fails(&d, "shard-0000-of-0003.part", "corrupt");
    std::fs::write(&p0, b"not a part").unwrap();
    merge_fails(&d, "shard-0000-of-0003.part", "corrupt");
    std::fs::write(&p0, &good).unwrap();
    ok(&merge(&d, &out), "merge after repair");

    // A part of another shard under this name, and parts of an older plan: stale.
    std::fs::copy(part(&d, 2, k), &p0).unwrap();
    merge_fails(&d, "shard-0000-of-0003.part", "stale");
    std::fs::write(&p0, &good).unwrap();
    let t0 = tris(&d, 0, k);
    let old_tris = std::fs::read(&t0).unwrap();
    let o = esvo(&[
        "build",
        s(&mesh),
        "--levels",
        &levels.to_string(),
        "--plan",
        s(&d),
        "--shards",
        "3",
        "--contour-error",
        "14",
    ]);
    ok(&o, "replan");
    merge_fails(&d, "shard-0000-of-0003.part", "stale");

    // Triangle subsets: another plan's, another shard's, damaged, truncated, missing.
    let name = "shard-0000-of-0003.tris";
    let good_tris = std::fs::read(&t0).unwrap();
    assert_ne!(good_tris, old_tris, "the replan wrote a new subset");
    std::fs::write(&t0, &old_tris).unwrap();
    shard_fails(&d, 0, k, name, "stale");
    std::fs::copy(tris(&d, 1, k), &t0).unwrap();
    shard_fails(&d, 0, k, name, "stale");
    let mut bad = good_tris.clone();
    bad[good_tris.len() / 2] ^= 0x04;
    std::fs::write(&t0, &bad).unwrap();
    shard_fails(&d, 0, k, name, "corrupt");
    std::fs::write(&t0, &good_tris[..good_tris.len() - 9]).unwrap();
    shard_fails(&d, 0, k, name, "corrupt");
    std::fs::write(&t0, b"ESVOTRI1").unwrap();
    shard_fails(&d, 0, k, name, "corrupt");
    std::fs::remove_file(&t0).unwrap();
    shard_fails(&d, 0, k, name, "missing");
    std::fs::write(&t0, &good_tris).unwrap();

    // The shards read only their subsets: with the mesh gone they build the same bytes.
    let single14 = dir.path().join("single14.esvo");
    let o = esvo(&[
        "build",
        s(&mesh),
        "-o",
        s(&single14),
        "--levels",
        &levels.to_string(),
        "--contour-error",
        "14",
    ]);
    ok(&o, "single build, --contour-error 14");
    let moved = mesh.with_extension("moved");
    std::fs::rename(&mesh, &moved).unwrap();
    for i in 0..k {
        ok(&shard(&d, i, k), &format!("shard {i} without the mesh"));
    }
    ok(&merge(&d, &out), "merge without the mesh");
    assert!(std::fs::read(&out).unwrap() == std::fs::read(&single14).unwrap());
    std::fs::rename(&moved, &mesh).unwrap();

    // A shard of the wrong count, no plan at all.
    let o = shard(&d, 0, 4);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("3 shards"));
    let o = merge(&dir.path().join("nothing"), &out);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("manifest.json"));
    // Usage errors: exit 2.
    for args in [
        vec!["build", "--plan", s(&d)],
        vec!["build", "--plan", s(&d), "--shard", "3/3"],
        vec!["build", "--plan", s(&d), "--shard", "x"],
        vec![
            "build",
            s(&mesh),
            "--plan",
            s(&d),
            "--shards",
            "0",
            "--levels",
            "5",
        ],
        vec!["build", "--plan", s(&d), "--merge"],
    ] {
        let o = esvo(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
    }
}

/// The fenced ```yaml blocks of docs/DISTRIBUTED.md.
fn yaml_blocks() -> Vec<String> {
    let doc = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/DISTRIBUTED.md"))
        .unwrap();
    let mut blocks = Vec::new();
    let mut cur: Option<String> = None;
    for line in doc.lines() {
        match (&mut cur, line.trim_start()) {
            (None, l) if l.starts_with("```yaml") => cur = Some(String::new()),
            (Some(_), l) if l.starts_with("```") => blocks.push(cur.take().unwrap()),
            (Some(b), _) => {
                b.push_str(line);
                b.push('\n');
            }
            _ => {}
        }
    }
    blocks
}

#[test]
fn the_kubernetes_example_is_an_indexed_job_and_a_merge_job() {
    use yaml_rust2::{Yaml, YamlLoader};
    let docs: Vec<Yaml> = yaml_blocks()
        .iter()
        .flat_map(|b| YamlLoader::load_from_str(b).unwrap())
        .collect();
    let jobs: Vec<&Yaml> = docs
        .iter()
        .filter(|d| d["kind"].as_str() == Some("Job"))
        .collect();
    assert_eq!(jobs.len(), 3, "a plan, a shard and a merge Job");
    let command = |j: &Yaml| -> String {
        let c = &j["spec"]["template"]["spec"]["containers"][0];
        let mut words: Vec<String> = c["command"]
            .as_vec()
            .unwrap()
            .iter()
            .map(|w| w.as_str().unwrap().to_string())
            .collect();
        if let Some(a) = c["args"].as_vec() {
            words.extend(a.iter().map(|w| w.as_str().unwrap().to_string()));
        }
        words.join(" ")
    };
    let mut saw = [false; 3];
    for j in &jobs {
        assert_eq!(j["apiVersion"].as_str(), Some("batch/v1"));
        let spec = &j["spec"]["template"]["spec"];
        assert_eq!(spec["restartPolicy"].as_str(), Some("Never"));
        // Every pod mounts the shared plan folder.
        let claim = spec["volumes"][0]["persistentVolumeClaim"]["claimName"].as_str();
        assert!(claim.is_some(), "{j:?}");
        let cmd = command(j);
        assert!(cmd.contains("esvo build"), "{cmd}");
        if j["spec"]["completionMode"].as_str() == Some("Indexed") {
            let n = j["spec"]["completions"].as_i64().unwrap();
            assert_eq!(j["spec"]["parallelism"].as_i64(), Some(n));
            assert!(
                cmd.contains(&format!("--shard $(JOB_COMPLETION_INDEX)/{n}"))
                    || cmd.contains(&format!("--shard \"$JOB_COMPLETION_INDEX/{n}\"")),
                "{cmd}"
            );
            saw[1] = true;
        } else if cmd.contains("--merge") {
            assert!(cmd.contains("-o "), "{cmd}");
            saw[2] = true;
        } else {
            assert!(cmd.contains("--shards"), "{cmd}");
            saw[0] = true;
        }
    }
    assert_eq!(saw, [true; 3]);
}

/// Slurm here: root, the daemons and clients installed (`.ci/run` installs them).
fn slurm_available() -> bool {
    let have = |c: &str| {
        std::process::Command::new("sh")
            .args(["-c", &format!("PATH=$PATH:/usr/sbin command -v {c}")])
            .output()
            .is_ok_and(|o| o.status.success())
    };
    let root = std::process::Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| o.stdout.starts_with(b"0\n"));
    let ok = root
        && ["slurmctld", "slurmd", "munged", "sbatch", "mungekey"]
            .iter()
            .all(|c| have(c));
    if !ok {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "Slurm (slurmctld, slurmd, munge, slurm-client) and root are required under CI=true"
        );
        eprintln!("note: no local Slurm (needs root, slurmctld, slurmd, munge); skipping");
    }
    ok
}

#[test]
fn the_slurm_script_builds_the_same_bytes_and_fails_with_a_shard() {
    if !slurm_available() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mesh = generated_mesh(dir.path());
    let levels = 10;
    let want = single(&mesh, &dir.path().join("single.esvo"), levels);
    let root = env!("CARGO_MANIFEST_DIR");
    let o = std::process::Command::new("bash")
        .arg(format!("{root}/tests/slurm/run.sh"))
        .args([env!("CARGO_BIN_EXE_esvo"), s(&mesh), s(dir.path())])
        .arg(levels.to_string())
        .current_dir(dir.path())
        .output()
        .unwrap();
    let log = format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{log}");
    assert!(
        std::fs::read(dir.path().join("slurm.esvo")).unwrap() == want,
        "{log}"
    );
    // The failing run: the script exited non-zero and the merge did not run.
    assert!(log.contains("failing run: exit 1"), "{log}");
    assert!(!dir.path().join("failed.esvo").exists(), "{log}");
}
