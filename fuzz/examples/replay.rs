//! Replay `.esvo` inputs (files or folders, e.g. a corpus or `regressions/`) through the same
//! checks as the `esvo_parse` target, in an ordinary build (no sanitizer, no libFuzzer), and
//! count the outcomes: rejected, decoded (and laid out and validated), or panicked.
//!
//! `cargo run --release --example replay -- corpus/esvo_parse regressions`

#[path = "../common/checksums.rs"]
mod checksums;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use esvo::octree::{file, layout, validate};

#[derive(Default)]
struct Counts {
    rejected: usize,
    decoded: usize,
    panicked: usize,
}

fn check(data: &[u8], counts: &mut Counts, name: &str) {
    let r = catch_unwind(AssertUnwindSafe(|| match file::parse(data) {
        Err(_) => false,
        Ok(f) => {
            let o = layout(&f.tree, f.header.transform).expect("decoded file lays out");
            validate::validate(&o).expect("decoded file validates");
            true
        }
    }));
    match r {
        Ok(false) => counts.rejected += 1,
        Ok(true) => counts.decoded += 1,
        Err(_) => {
            counts.panicked += 1;
            eprintln!("  ^ panicked on {name}");
        }
    }
}

fn main() {
    let mut files: Vec<PathBuf> = Vec::new();
    for arg in std::env::args_os().skip(1) {
        let p = PathBuf::from(arg);
        if p.is_dir() {
            let mut v: Vec<PathBuf> = std::fs::read_dir(&p).unwrap().map(|e| e.unwrap().path()).collect();
            v.sort();
            files.extend(v);
        } else {
            files.push(p);
        }
    }
    let (mut raw, mut fixed) = (Counts::default(), Counts::default());
    for f in &files {
        let data = std::fs::read(f).unwrap();
        let name = f.display().to_string();
        check(&data, &mut raw, &name);
        let mut g = data.clone();
        checksums::fix_checksums(&mut g);
        check(&g, &mut fixed, &format!("{name} (checksums fixed)"));
    }
    println!("{} inputs", files.len());
    println!("as is:           {} rejected, {} decoded+validated, {} panicked", raw.rejected, raw.decoded, raw.panicked);
    println!("checksums fixed: {} rejected, {} decoded+validated, {} panicked", fixed.rejected, fixed.decoded, fixed.panicked);
}
