//! Fuzz the in-memory validator: corrupt words of a small valid octree and require that
//! whatever `validate` accepts can be walked by `Octree::to_tree` without a panic.
//!
//! Input: byte 0 picks one of the base octrees (see `bases`); the rest is a list of 8-byte
//! patches `[index: u32 LE, value: u32 LE]`, each overwriting `words[index % words.len()]`.
#![no_main]

use std::sync::OnceLock;

use esvo::shapes::{self, ShapeOptions};
use esvo::octree::{layout, validate, AttributeKind, Octree};
use libfuzzer_sys::fuzz_target;

fn bases() -> &'static [Octree] {
    static BASES: OnceLock<Vec<Octree>> = OnceLock::new();
    BASES.get_or_init(|| {
        let sphere = shapes::Sphere { center: glam::DVec3::splat(0.5), radius: 0.3 };
        let mut out = Vec::new();
        for attributes in [AttributeKind::None, AttributeKind::Raw, AttributeKind::Dxt] {
            for contours in [false, true] {
                let opts = ShapeOptions { attributes, contours, ..ShapeOptions::new(4) };
                let tree = shapes::generate(&sphere, opts);
                let octree = layout(&tree, Default::default()).expect("base octree lays out");
                validate::validate(&octree).expect("base octree validates");
                out.push(octree);
            }
        }
        out
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&pick, patches)) = data.split_first() else { return };
    let bases = bases();
    let mut octree = bases[pick as usize % bases.len()].clone();
    let len = octree.words.len();
    for p in patches.chunks_exact(8) {
        let index = u32::from_le_bytes(p[..4].try_into().unwrap()) as usize % len;
        octree.words[index] = u32::from_le_bytes(p[4..].try_into().unwrap());
    }
    if validate::validate(&octree).is_ok() {
        // Must not panic: validate promises every index `to_tree` follows is in range.
        let _ = octree.to_tree();
    }
});
