//! Mesh input tests: robustness: mutated and truncated inputs must never panic.

use super::*;

fn mutate_and_load(dir: &Path, name: &str, original: &[u8], rounds: usize, seed: u64) {
    mutate_and_load_via(dir, name, original, None, rounds, seed);
}

/// Mutates `name`, then loads `entry` (or `name` itself).
fn mutate_and_load_via(
    dir: &Path,
    name: &str,
    original: &[u8],
    entry: Option<&str>,
    rounds: usize,
    seed: u64,
) {
    let mut rng = Rng(seed);
    for round in 0..rounds {
        let mut data = original.to_vec();
        match round % 3 {
            0 => data.truncate(rng.index(original.len())),
            1 => {
                for _ in 0..1 + rng.index(4) {
                    let i = rng.index(data.len());
                    data[i] = rng.next() as u8;
                }
            }
            _ => {
                // Replace a digit run with a large number.
                let i = rng.index(data.len());
                if let Some(k) = data[i..].iter().position(u8::is_ascii_digit) {
                    let at = i + k;
                    let big = ["4294967295", "99999999999", "-7", "1e30", "nan"][rng.index(5)];
                    data.splice(at..at + 1, big.bytes());
                }
            }
        }
        let written = write(dir, name, &data);
        let p = entry.map_or(written, |e| dir.join(e));
        if let Err(e) = load(&p, &lenient()) {
            let e = e.to_string();
            assert!(!e.contains("parser panic"), "{name} round {round}: {e}");
        }
    }
}

#[test]
fn mutated_inputs_never_panic() {
    // ESVO_FUZZ_ROUNDS raises the number of mutations per format for a longer exploratory run.
    let rounds = std::env::var("ESVO_FUZZ_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300);
    let dir = tempfile::tempdir().unwrap();
    let obj = "mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 1\nvn 0 0 1\n\
               usemtl a\nf 1/1/1 2/2/1 3/1/1 4/2/1\nf -1 -2 -3\n";
    write(
        dir.path(),
        "m.mtl",
        "newmtl a\nKd 1 0.5 0.25\nd 0.5\nmap_Kd -s 1 1 1 t.png\n",
    );
    write_png(&dir.path().join("t.png"), 1, 1, &[[9, 9, 9, 9]]);
    mutate_and_load(dir.path(), "f.obj", obj.as_bytes(), rounds, 1);
    let mtl = "newmtl a\nKd 1 0.5 0.25\nd 0.5\nmap_Kd -s 1 1 1 t.png\nmap_d -clamp on t.png\n";
    write(dir.path(), "f.obj", obj);
    mutate_and_load_via(
        dir.path(),
        "m.mtl",
        mtl.as_bytes(),
        Some("f.obj"),
        rounds / 2,
        6,
    );
    mutate_and_load(dir.path(), "f.ply", PLY_ASCII.as_bytes(), rounds, 2);
    mutate_and_load(dir.path(), "g.ply", &ply_binary(true), rounds, 3);
    mutate_and_load(dir.path(), "f.glb", &textured_glb(None), rounds, 4);
    let uri = format!(
        "data:application/octet-stream;base64,{}",
        base64(&quad_positions())
    );
    mutate_and_load(dir.path(), "f.gltf", strip_gltf(&uri).as_bytes(), rounds, 5);
}
