//! Fuzz the `.esvo` file reader.
//!
//! Any byte string may be rejected with a `FormatError`, but must never panic, and a file that
//! decodes must always lay out and validate: a failure of either is a reader bug, so it panics
//! here and libFuzzer reports it.
#![no_main]

use esvo::octree::{file, layout, validate};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(f) = file::parse(data) else { return };
    let octree = match layout(&f.tree, f.header.transform) {
        Ok(o) => o,
        Err(e) => panic!("decoded file does not lay out: {e}"),
    };
    if let Err(e) = validate::validate(&octree) {
        panic!("laid-out decoded file does not validate: {e}");
    }
});
