//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

/// `../shared/scenes`, or `None` (with a note) outside CI when it is absent; under CI=true a
/// missing folder fails the test.
pub fn scenes() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/scenes");
    if p.is_dir() {
        return Some(p);
    }
    assert!(
        std::env::var("CI").as_deref() != Ok("true"),
        "{} is missing under CI=true",
        p.display()
    );
    eprintln!(
        "note: {} not found; skipping the shared-scene part",
        p.display()
    );
    None
}

/// Run the `esvo` binary.
pub fn esvo(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_esvo"))
        .args(args)
        .output()
        .unwrap()
}
