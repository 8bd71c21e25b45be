//! Compiles the GPU ray caster (`shaders/trace.wgsl`) and its ray generation pass
//! (`shaders/raygen.wgsl`) to SPIR-V with naga, so that building esvo needs no shader compiler
//! installed, and marks every float add, subtract, multiply and
//! divide `NoContraction`: drivers may otherwise fuse `a * b + c` into one FMA, which the CPU
//! ray caster does not do, and the two would round differently.

//!
//! The shader's constants, descriptor accessors and uniform block are not written in the shader:
//! they are generated from `src/interface.rs`, `src/octree/descriptor.rs` and `src/dxt/layout.rs` (the crate's
//! definitions, included here at the crate's module paths) and put ahead of it; the whole
//! source is kept as `trace.wgsl` in OUT_DIR, where tests/shader_interface.rs reflects it.

use std::path::PathBuf;

#[allow(dead_code)]
#[path = "src/interface.rs"]
mod interface;

#[allow(dead_code)]
#[path = "src/octree/descriptor.rs"]
mod descriptor;

#[allow(dead_code)]
#[path = "src/dxt/layout.rs"]
mod dxt_layout;

/// `crate::octree::descriptor`, as `src/interface.rs` names it.
mod octree {
    pub(crate) use super::descriptor;
}

/// `crate::dxt::layout`, as `src/interface.rs` names it.
mod dxt {
    pub(crate) use super::dxt_layout as layout;
}

/// The shaders: file, and whether it computes in f64 (the ray generation pass, which devices
/// without 64-bit floats cannot run; the host generates their rays).
const SHADERS: [(&str, bool); 2] = [("shaders/trace.wgsl", false), ("shaders/raygen.wgsl", true)];

fn main() {
    println!("cargo:rerun-if-changed=src/interface.rs");
    println!("cargo:rerun-if-changed=src/octree/descriptor.rs");
    println!("cargo:rerun-if-changed=src/dxt/layout.rs");
    println!("cargo:rerun-if-changed=build.rs");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    for (path, f64) in SHADERS {
        compile(path, f64, &out_dir);
    }
}

/// Compile `path` (with the generated declarations ahead of it) to `OUT_DIR/NAME.spv`, keeping
/// the whole source as `OUT_DIR/NAME.wgsl`.
fn compile(path: &str, f64: bool, out_dir: &std::path::Path) {
    println!("cargo:rerun-if-changed={path}");
    let shader = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let source = interface::wgsl() + &shader;
    let stem = std::path::Path::new(path)
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap();
    let wgsl = out_dir.join(format!("{stem}.wgsl"));
    std::fs::write(&wgsl, &source).unwrap_or_else(|e| panic!("{}: {e}", wgsl.display()));
    let module = naga::front::wgsl::parse_str(&source)
        .unwrap_or_else(|e| panic!("{}", e.emit_to_string_with_path(&source, path)));
    let caps = if f64 {
        naga::valid::Capabilities::FLOAT64
    } else {
        naga::valid::Capabilities::empty()
    };
    let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}", e.emit_to_string_with_path(&source, path)));
    let policy = naga::proc::BoundsCheckPolicy::Restrict;
    let options = naga::back::spv::Options {
        lang_version: (1, 0),
        bounds_check_policies: naga::proc::BoundsCheckPolicies {
            index: policy,
            buffer: policy,
            image_load: policy,
            binding_array: policy,
        },
        flags: naga::back::spv::WriterFlags::empty(),
        ..Default::default()
    };
    let words = naga::back::spv::write_vec(&module, &info, &options, None)
        .unwrap_or_else(|e| panic!("{path}: SPIR-V: {e}"));
    let words = no_contraction(&words);
    let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
    let out = out_dir.join(format!("{stem}.spv"));
    std::fs::write(&out, bytes).unwrap_or_else(|e| panic!("{}: {e}", out.display()));
}

/// Adds `OpDecorate %r NoContraction` for the result of every float arithmetic instruction.
fn no_contraction(words: &[u32]) -> Vec<u32> {
    const OP_DECORATE: u32 = 71;
    const OP_MEMBER_DECORATE: u32 = 72;
    const NO_CONTRACTION: u32 = 42;
    // OpFNegate, OpFAdd, OpFSub, OpFMul, OpFDiv, OpVectorTimesScalar, OpDot.
    const FLOAT_OPS: [u32; 7] = [127, 129, 131, 133, 136, 142, 148];
    let mut results = Vec::new();
    let mut first_annotation = None;
    let mut i = 5;
    while i < words.len() {
        let count = (words[i] >> 16) as usize;
        let op = words[i] & 0xffff;
        assert!(
            count > 0 && i + count <= words.len(),
            "malformed SPIR-V at word {i}"
        );
        if (op == OP_DECORATE || op == OP_MEMBER_DECORATE) && first_annotation.is_none() {
            first_annotation = Some(i);
        }
        if FLOAT_OPS.contains(&op) {
            results.push(words[i + 2]);
        }
        i += count;
    }
    let at = first_annotation.expect("naga emitted no decorations (bindings are decorated)");
    let mut out = Vec::with_capacity(words.len() + 3 * results.len());
    out.extend_from_slice(&words[..at]);
    for r in results {
        out.extend_from_slice(&[3 << 16 | OP_DECORATE, r, NO_CONTRACTION]);
    }
    out.extend_from_slice(&words[at..]);
    out
}
