//! Write the seed corpora: small valid `.esvo` files for `esvo_parse` (the shapes of
//! `esvo shape`, levels 1..=4, every attribute kind, with and without contours) and one
//! "no patch" input per base octree for `octree_validate`.
//!
//! Run from `fuzz/`: `cargo run --example gen_corpus` (stable, no sanitizer needed).

use std::path::Path;

use esvo::shapes::{self, Shape, ShapeOptions};
use esvo::octree::{file, AttributeKind};
use glam::DVec3;

fn main() {
    let parse_dir = Path::new("corpus/esvo_parse");
    let validate_dir = Path::new("corpus/octree_validate");
    std::fs::create_dir_all(parse_dir).unwrap();
    std::fs::create_dir_all(validate_dir).unwrap();
    let sphere = shapes::Sphere { center: DVec3::splat(0.5), radius: 0.4 };
    let cube = shapes::SolidBox { min: DVec3::splat(0.3), max: DVec3::splat(0.7) };
    let plane = shapes::Plane { normal: DVec3::new(0.3, 1.0, 0.2).normalize(), offset: 0.5 };
    let list: [(&str, &dyn Shape); 3] = [("sphere", &sphere), ("box", &cube), ("plane", &plane)];
    let mut n = 0;
    for (name, shape) in list {
        for levels in [1, 2, 4] {
            for attributes in [AttributeKind::None, AttributeKind::Raw, AttributeKind::Dxt] {
                for contours in [false, true] {
                    let opts = ShapeOptions { attributes, contours, ..ShapeOptions::new(levels) };
                    let tree = shapes::generate(shape, opts);
                    let bytes = file::encode(&tree, Default::default()).expect("encode");
                    let c = if contours { "-contours" } else { "" };
                    let path = parse_dir.join(format!("{name}-l{levels}-{}{c}.esvo", attributes.name()));
                    std::fs::write(&path, &bytes).unwrap();
                    n += 1;
                }
            }
        }
    }
    // The validate target's bases are picked by the first byte (6 bases).
    for k in 0..6u8 {
        std::fs::write(validate_dir.join(format!("base{k}")), [k]).unwrap();
    }
    println!("wrote {n} files to {} and 6 to {}", parse_dir.display(), validate_dir.display());
}
