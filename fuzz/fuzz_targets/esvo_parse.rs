//! Fuzz the `.esvo` file reader.
//!
//! Any byte string may be rejected with a `FormatError`, but must never panic, and a file that
//! decodes must always lay out and validate: a failure of either is a reader bug, so it panics
//! here and libFuzzer reports it.
//!
//! Every header, directory and slice is CRC-32 checked, which random mutation almost never gets
//! past. So each input is parsed twice: as it is (the checksum paths), and with all checksums
//! recomputed (`fix_checksums`), which lets mutations reach the directory and slice decoders.
#![no_main]

use esvo::octree::{file, layout, validate};
use libfuzzer_sys::fuzz_target;

#[path = "../common/checksums.rs"]
mod checksums;
use checksums::{fix_checksums, known_offset_overflow};

fn skip_known() -> bool {
    static SKIP: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *SKIP.get_or_init(|| std::env::var_os("ESVO_FUZZ_SKIP_KNOWN").is_some_and(|v| v == "1"))
}

fn check(data: &[u8]) {
    let Ok(f) = file::parse(data) else { return };
    let octree = match layout(&f.tree, f.header.transform) {
        Ok(o) => o,
        Err(e) => panic!("decoded file does not lay out: {e}"),
    };
    if let Err(e) = validate::validate(&octree) {
        panic!("laid-out decoded file does not validate: {e}");
    }
}

fuzz_target!(|data: &[u8]| {
    if skip_known() && known_offset_overflow(data) {
        return;
    }
    check(data);
    let mut fixed = data.to_vec();
    fix_checksums(&mut fixed);
    if fixed != data {
        check(&fixed);
    }
});
