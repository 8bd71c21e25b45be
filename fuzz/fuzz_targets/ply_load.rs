//! Fuzz the PLY reader: `esvo::mesh::load_bytes` on arbitrary bytes named `fuzz.ply`
//! never panics, and every mesh it accepts keeps the documented invariants
//! (`common/mesh_check.rs`).
#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "../common/mesh_check.rs"]
mod mesh_check;

fuzz_target!(|data: &[u8]| {
    mesh_check::check("fuzz.ply", data);
});
