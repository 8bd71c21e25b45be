//! The shader interface is one definition: the WGSL that build.rs generated from
//! `src/interface.rs` and compiled (kept in OUT_DIR) declares a uniform block whose size and
//! member offsets, as naga lays them out, are those of the Rust `Params` the crate uploads, and
//! constants whose values are the crate's.

use std::mem::{offset_of, size_of};

use esvo::interface::{
    attach, Params, BEAM_BLOCK, DIR_EPSILON, HIT_WORDS, PAGE_DWORDS, ROOT_SCALE,
};

const SOURCE: &str = include_str!(concat!(env!("OUT_DIR"), "/trace.wgsl"));

fn module() -> naga::Module {
    naga::front::wgsl::parse_str(SOURCE).unwrap_or_else(|e| panic!("{}", e.emit_to_string(SOURCE)))
}

#[test]
fn the_uniform_block_has_the_rust_layout() {
    let module = module();
    let (_, ty) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some("Params"))
        .expect("the shader declares Params");
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        panic!("Params is not a struct");
    };
    // Validation computes the layout the SPIR-V back end writes (uniform address space rules).
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .expect("the generated shader validates");
    let rust: Vec<(&str, usize)> = vec![
        ("origin", offset_of!(Params, origin)),
        ("origin_size", offset_of!(Params, origin_size)),
        ("width", offset_of!(Params, width)),
        ("height", offset_of!(Params, height)),
        ("flags", offset_of!(Params, flags)),
        ("max_iterations", offset_of!(Params, max_iterations)),
        ("dir_size", offset_of!(Params, dir_size)),
        ("beam_dir_size", offset_of!(Params, beam_dir_size)),
        ("t_max", offset_of!(Params, t_max)),
        ("attributes", offset_of!(Params, attributes)),
        ("root", offset_of!(Params, root)),
        ("beam_cw", offset_of!(Params, beam_cw)),
        ("beam_ch", offset_of!(Params, beam_ch)),
        ("chunk_shift", offset_of!(Params, chunk_shift)),
        ("inf", offset_of!(Params, inf)),
        ("uniform_color", offset_of!(Params, uniform_color)),
        ("pad", offset_of!(Params, pad)),
        ("srgb", offset_of!(Params, srgb)),
    ];
    let shader: Vec<(&str, usize)> = members
        .iter()
        .map(|m| (m.name.as_deref().unwrap_or("?"), m.offset as usize))
        .collect();
    assert_eq!(shader, rust, "member offsets (WGSL vs Rust)");
    assert_eq!(
        Params::WGSL_MEMBERS.len(),
        rust.len(),
        "every member is checked"
    );
    assert_eq!(*span as usize, size_of::<Params>(), "uniform block size");
}

#[test]
fn the_shader_constants_are_the_crates() {
    let module = module();
    let value = |name: &str| -> naga::Literal {
        let (_, c) = module
            .constants
            .iter()
            .find(|(_, c)| c.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("the shader declares {name}"));
        match module.global_expressions[c.init] {
            naga::Expression::Literal(l) => l,
            ref e => panic!("{name}: not a literal: {e:?}"),
        }
    };
    let u = |name: &str| match value(name) {
        naga::Literal::U32(v) => v,
        l => panic!("{name}: {l:?}"),
    };
    assert_eq!(u("S_MAX"), ROOT_SCALE);
    assert_eq!(u("PAGE_DWORDS") as usize, PAGE_DWORDS);
    assert_eq!(u("HIT_WORDS") as usize, HIT_WORDS);
    assert_eq!(u("BEAM_BLOCK"), BEAM_BLOCK);
    assert_eq!(u("ATTACH_DXT"), attach::COLOR_NORMAL_DXT);
    assert_eq!(u("ATTACH_RAW"), attach::COLOR_NORMAL_RAW);
    assert_eq!(u("ATTACH_NORMAL_DXT"), attach::NORMAL_DXT);
    assert_eq!(u("ATTACH_NORMAL_RAW"), attach::NORMAL_RAW);
    match value("DIR_EPSILON") {
        naga::Literal::F32(v) => assert_eq!(v.to_bits(), DIR_EPSILON.to_bits()),
        l => panic!("DIR_EPSILON: {l:?}"),
    }
    // The crate's homes of these values are the interface's.
    assert_eq!(esvo::octree::ROOT_SCALE, ROOT_SCALE);
    assert_eq!(
        esvo::cpu_trace::DIR_EPSILON.to_bits(),
        DIR_EPSILON.to_bits()
    );
    assert_eq!(esvo::render::BEAM_BLOCK, BEAM_BLOCK);
}
