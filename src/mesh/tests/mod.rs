//! Tests of the mesh input layer: synthetic files written to a temp dir, texture sampling, and
//! the shared scenes (skipped with a note when the scene folder is absent, unless `CI=true`).

use super::*;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::test_rng::Rng;

mod color;
mod gltf;
mod obj;
mod ply;
mod polygon;
mod robust;
mod scenes;
mod texture;

use gltf::{quad_positions, strip_gltf, textured_glb};
use ply::{ply_binary, PLY_ASCII};

// ---------------------------------------------------------------------------------------------
// helpers

fn write(dir: &Path, name: &str, content: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    fs::write(&p, content).unwrap();
    p
}

fn lenient() -> LoadOptions {
    LoadOptions {
        strict: false,
        height_maps: false,
    }
}

fn strict() -> LoadOptions {
    LoadOptions {
        strict: true,
        height_maps: false,
    }
}

fn load_err(path: &Path, opts: &LoadOptions) -> String {
    match load(path, opts) {
        Ok(m) => panic!("expected an error loading {}, got {m:?}", path.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_contains(haystack: &str, needle: &str) {
    assert!(
        haystack.contains(needle),
        "expected {needle:?} in {haystack:?}"
    );
}

fn write_png(path: &Path, w: u32, h: u32, px: &[[u8; 4]]) {
    if let Some(parent) = path.parent() {
        fs::create_dir_all(parent).unwrap();
    }
    let mut img = image::RgbaImage::new(w, h);
    for (i, p) in img.pixels_mut().enumerate() {
        *p = image::Rgba(px[i]);
    }
    img.save(path).unwrap();
}

fn png_bytes(w: u32, h: u32, px: &[[u8; 4]]) -> Vec<u8> {
    let mut img = image::RgbaImage::new(w, h);
    for (i, p) in img.pixels_mut().enumerate() {
        *p = image::Rgba(px[i]);
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

fn base64(data: &[u8]) -> String {
    const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::new();
    for c in data.chunks(3) {
        let n = (c[0] as u32) << 16
            | (*c.get(1).unwrap_or(&0) as u32) << 8
            | *c.get(2).unwrap_or(&0) as u32;
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[(n >> (18 - 6 * k) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}
