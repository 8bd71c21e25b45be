//! Shared check of the mesh-reader fuzz targets: any byte string may be rejected with a
//! `MeshError`, but the reader must never panic (libfuzzer-sys's panic hook aborts even on a
//! panic that `load_bytes` catches), and every mesh it returns must keep the invariants that
//! `esvo::mesh::Mesh` documents.

use esvo::mesh::{load_bytes, LoadOptions};
use std::path::Path;

/// Loads `data` as if it were the file `name` in a folder that does not exist (so references
/// to MTL files, textures and buffers fail like missing files) and checks the result.
pub fn check(name: &str, data: &[u8]) {
    let path = Path::new("/nonexistent-esvo-fuzz").join(name);
    let Ok(m) = load_bytes(&path, data, &LoadOptions::default()) else {
        return;
    };
    let n = m.positions.len();
    assert_eq!(m.normals.len(), n, "one normal per vertex");
    assert_eq!(m.uvs.len(), n, "one uv per vertex");
    assert!(!m.triangles.is_empty(), "a loaded mesh has triangles");
    assert!(!m.materials.is_empty(), "a loaded mesh has a material");
    if let Some(c) = &m.colors {
        assert_eq!(c.len(), n, "one colour per vertex");
        assert!(c.iter().all(|c| c.is_finite()), "finite colours");
    }
    let (lo, hi) = m.bounds;
    for t in &m.triangles {
        assert!((t.material as usize) < m.materials.len(), "material index");
        for &k in &t.v {
            let p = m.positions[k as usize];
            assert!(p.is_finite(), "finite position");
            assert!(
                p.cmpge(lo).all() && p.cmple(hi).all(),
                "bounds hold the vertices"
            );
        }
        let [a, b, c] = t.v;
        assert!(a != b && b != c && a != c, "degenerate triangle kept");
    }
    for v in &m.normals {
        assert!(
            v.is_finite() && (v.length() - 1.0).abs() < 1e-3,
            "unit normal {v}"
        );
    }
    assert!(m.uvs.iter().all(|uv| uv.is_finite()), "finite uvs");
    for mat in &m.materials {
        for t in [mat.texture, mat.alpha_texture].into_iter().flatten() {
            assert!((t as usize) < m.textures.len(), "texture index");
        }
    }
}
