//! The shader interface is one definition: the WGSL that build.rs generated from
//! `src/interface.rs` and compiled (kept in OUT_DIR) declares a uniform block whose size and
//! member offsets, as naga lays them out, are those of the Rust `Params` the crate uploads,
//! constants whose values are the crate's (the child descriptor's bits from
//! `octree::descriptor`, the block and DXT line-table geometry, the contour word's fields, the
//! uniform block's and the hit record's flag bits, the colour, normal and DXT block fields of
//! `dxt::layout`), and the descriptor accessor and bit-field functions; the hand-written shader
//! restates none of these bits.

use std::mem::{offset_of, size_of};

use esvo::dxt::layout as dl;
use esvo::interface::{
    attach, contour_bits, flags, hit_flags, Params, BEAM_BLOCK, BEAM_MARGIN, DIR_EPSILON,
    HIT_WORDS, NO_ROOT, PAGE_DWORDS, ROOT_SCALE, SLAB_ROUND_OFF, SLAB_ROUND_OFF_SIZES,
};
use esvo::octree::{block, descriptor};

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
        ("beam_scale", offset_of!(Params, beam_scale)),
        ("pad", offset_of!(Params, pad)),
        ("beam_reach", offset_of!(Params, beam_reach)),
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
    assert_eq!(u("BEAM_MARGIN"), BEAM_MARGIN);
    assert_eq!(u("ATTACH_DXT"), attach::COLOR_NORMAL_DXT);
    assert_eq!(u("ATTACH_RAW"), attach::COLOR_NORMAL_RAW);
    assert_eq!(u("ATTACH_NORMAL_DXT"), attach::NORMAL_DXT);
    assert_eq!(u("ATTACH_NORMAL_RAW"), attach::NORMAL_RAW);
    assert_eq!(u("NO_ROOT"), NO_ROOT);
    assert_eq!(u("FLAG_CONTOURS"), flags::CONTOURS);
    assert_eq!(u("FLAG_BEAM"), flags::BEAM);
    assert_eq!(u("FLAG_COLORS"), flags::COLORS);
    assert_eq!(u("FLAG_NORMAL_COLORS"), flags::NORMAL_COLORS);
    assert_eq!(u("FLAG_DEPTH_COLORS"), flags::DEPTH_COLORS);
    assert_eq!(u("FLAG_ITERATION_COLORS"), flags::ITERATION_COLORS);
    assert_eq!(u("FLAG_LEVEL_COLORS"), flags::LEVEL_COLORS);
    {
        use esvo::interface::counters as c;
        assert_eq!(u("COUNT_ITERATIONS_LO"), c::ITERATIONS_LO);
        assert_eq!(u("COUNT_ITERATIONS_HI"), c::ITERATIONS_HI);
        assert_eq!(u("COUNT_HITS"), c::HITS);
        assert_eq!(u("COUNT_CAPPED"), c::CAPPED);
        assert_eq!(u("COUNT_T_MIN"), c::T_MIN);
        assert_eq!(u("COUNT_T_MAX"), c::T_MAX);
        assert_eq!(u("COUNT_CHUNK"), c::CHUNK);
    }
    assert_eq!(u("HIT_FLAG_HIT"), hit_flags::HIT);
    assert_eq!(u("HIT_FLAG_CAPPED"), hit_flags::CAPPED);
    // The block's and the DXT line table's geometry, at their crate homes.
    assert_eq!(u("BLOCK_INFO_DWORDS") as usize, block::BLOCK_INFO_DWORDS);
    assert_eq!(u("DXT_LINE_DWORDS") as usize, block::DXT_LINE_DWORDS);
    assert_eq!(u("DXT_SLOT_NONE"), block::DXT_SLOT_NONE);
    assert_eq!(u("DXT_SLOT_GROUP"), block::DXT_SLOT_GROUP);
    // The child descriptor's bits, from octree::descriptor.
    assert_eq!(u("DESCRIPTOR_DWORDS"), descriptor::DESCRIPTOR_DWORDS);
    assert_eq!(u("CHILD_PTR_SHIFT"), descriptor::CHILD_PTR_SHIFT);
    assert_eq!(u("FAR_BIT"), descriptor::FAR_BIT);
    assert_eq!(u("VALID_SHIFT"), descriptor::VALID_SHIFT);
    assert_eq!(u("CONTOUR_PTR_SHIFT"), descriptor::CONTOUR_PTR_SHIFT);
    assert_eq!(u("SHIFTED_VALID_BIT"), descriptor::SHIFTED_VALID_BIT);
    assert_eq!(u("SHIFTED_MASK_BIT"), descriptor::SHIFTED_MASK_BIT);
    // The contour word's fields.
    assert_eq!(u("CONTOUR_THICKNESS_SHIFT"), contour_bits::THICKNESS_SHIFT);
    assert_eq!(u("CONTOUR_POSITION_SHIFT"), contour_bits::POSITION_SHIFT);
    assert_eq!(u("CONTOUR_POSITION_BITS"), contour_bits::POSITION_BITS);
    assert_eq!(
        [
            u("CONTOUR_NX_SHIFT"),
            u("CONTOUR_NY_SHIFT"),
            u("CONTOUR_NZ_SHIFT")
        ],
        contour_bits::NORMAL_SHIFTS
    );
    assert_eq!(u("CONTOUR_NORMAL_BITS"), contour_bits::NORMAL_BITS);
    // BlockInfo, its attachment table, the DXT line table and the raw pool.
    assert_eq!(u("INFO_BACK"), block::block_info::BACK);
    assert_eq!(u("INFO_ATTACHMENTS"), block::block_info::ATTACHMENTS);
    assert_eq!(u("MAX_ATTACHMENTS"), block::block_info::MAX_ATTACHMENTS);
    assert_eq!(u("ATTACH_ENTRY_DWORDS"), block::block_info::ENTRY_DWORDS);
    assert_eq!(
        u("DXT_LINE_ENTRY_DWORDS") as usize,
        block::DXT_LINE_ENTRY_DWORDS
    );
    assert_eq!(u("DXT_SLOT_BITS"), block::DXT_SLOT_BITS);
    assert_eq!(u("RAW_VALUE_DWORDS") as usize, block::RAW_VALUE_DWORDS);
    // The attribute words' fields (dxt::layout).
    assert_eq!(u("CHANNEL_BITS"), dl::CHANNEL_BITS);
    assert_eq!(u("NORMAL_SIGN_SHIFT"), dl::NORMAL_SIGN_SHIFT);
    assert_eq!(u("NORMAL_AXIS_SHIFT"), dl::NORMAL_AXIS_SHIFT);
    assert_eq!(u("NORMAL_AXIS_BITS"), dl::NORMAL_AXIS_BITS);
    assert_eq!(u("NORMAL_U_SHIFT"), dl::NORMAL_U_SHIFT);
    assert_eq!(u("NORMAL_U_BITS"), dl::NORMAL_U_BITS);
    assert_eq!(u("NORMAL_V_SHIFT"), dl::NORMAL_V_SHIFT);
    assert_eq!(u("NORMAL_V_BITS"), dl::NORMAL_V_BITS);
    match value("NORMAL_ONE") {
        naga::Literal::I32(v) => assert_eq!(v, dl::NORMAL_ONE),
        l => panic!("NORMAL_ONE: {l:?}"),
    }
    assert_eq!(u("BLOCK_TEXELS"), dl::BLOCK_TEXELS);
    assert_eq!(u("BLOCK_DWORDS"), dl::BLOCK_DWORDS);
    assert_eq!(u("COLOR_HALF_DWORDS"), dl::COLOR_HALF_DWORDS);
    assert_eq!(u("NORMAL_HALF_DWORDS"), dl::NORMAL_HALF_DWORDS);
    assert_eq!(u("COLOR_ENDS"), dl::COLOR_ENDS);
    assert_eq!(u("COLOR_INDEX"), dl::COLOR_INDEX);
    assert_eq!(u("NORMAL_BASE"), dl::NORMAL_BASE);
    assert_eq!(u("NORMAL_U_INDEX"), dl::NORMAL_U_INDEX);
    assert_eq!(u("NORMAL_AXES"), dl::NORMAL_AXES);
    assert_eq!(u("NORMAL_V_INDEX"), dl::NORMAL_V_INDEX);
    assert_eq!(u("INDEX_BITS"), dl::INDEX_BITS);
    assert_eq!(u("HALF_WORD_BITS"), dl::HALF_WORD_BITS);
    assert_eq!(
        [u("R565_SHIFT"), u("G565_SHIFT"), u("B565_SHIFT")],
        dl::RGB565_SHIFT
    );
    assert_eq!(
        [u("R565_BITS"), u("G565_BITS"), u("B565_BITS")],
        dl::RGB565_BITS
    );
    assert_eq!(u("AXIS_EXP_BITS"), dl::AXIS_EXP_BITS);
    assert_eq!(
        [u("AXIS_QX_SHIFT"), u("AXIS_QY_SHIFT"), u("AXIS_QZ_SHIFT")],
        dl::AXIS_Q_SHIFT
    );
    assert_eq!(u("AXIS_Q_BITS"), dl::AXIS_Q_BITS);
    // Every generated constant is checked above (S_MAX and the f32 ones included).
    assert_eq!(esvo::interface::wgsl_constants().len(), 86);
    let declared = module.constants.iter().filter(|(_, c)| c.name.is_some());
    assert_eq!(declared.count(), 86, "constants the shader declares");
    for (name, v) in [
        ("DIR_EPSILON", DIR_EPSILON),
        ("SLAB_ROUND_OFF", SLAB_ROUND_OFF),
        ("SLAB_ROUND_OFF_SIZES", SLAB_ROUND_OFF_SIZES),
    ] {
        match value(name) {
            naga::Literal::F32(x) => assert_eq!(x.to_bits(), v.to_bits(), "{name}"),
            l => panic!("{name}: {l:?}"),
        }
    }
    // The crate's homes of these values are the interface's.
    assert_eq!(esvo::octree::ROOT_SCALE, ROOT_SCALE);
    assert_eq!(
        esvo::cpu_trace::DIR_EPSILON.to_bits(),
        DIR_EPSILON.to_bits()
    );
    assert_eq!(esvo::render::BEAM_BLOCK, BEAM_BLOCK);
    assert_eq!(esvo::render::BEAM_MARGIN, BEAM_MARGIN);
}

/// The crate's contour word, decoded by the shader's field constants, is the crate's decoding.
#[test]
fn the_contour_fields_decode_as_the_crates() {
    use esvo::contour::Contour;
    let sext = |v: u32, shift: u32, bits: u32| ((v << (32 - shift - bits)) as i32) >> (32 - bits);
    for (n, p, t) in [
        ([31, -32, 5], -64, 127),
        ([-1, 0, 31], 63, 0),
        ([7, -9, -32], 1, 64),
    ] {
        let c = Contour::from_fields(n, p, t).unwrap();
        let b = contour_bits::NORMAL_SHIFTS.map(|s| sext(c.0, s, contour_bits::NORMAL_BITS));
        assert_eq!(b, c.normal());
        assert_eq!(
            sext(
                c.0,
                contour_bits::POSITION_SHIFT,
                contour_bits::POSITION_BITS
            ),
            c.position()
        );
        assert_eq!(c.0 >> contour_bits::THICKNESS_SHIFT, c.thickness());
    }
}

#[test]
fn the_descriptor_accessors_are_declared() {
    let module = module();
    for name in [
        "child_ptr",
        "is_far",
        "valid_mask",
        "nonleaf_mask",
        "contour_ptr",
        "contour_mask",
        "field",
        "signed_field",
        "widen",
    ] {
        let (_, f) = module
            .functions
            .iter()
            .find(|(_, f)| f.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("the shader declares {name}"));
        let args = if matches!(name, "field" | "signed_field" | "widen") {
            &f.arguments[..1]
        } else {
            assert_eq!(f.arguments.len(), 1, "{name} takes one descriptor word");
            &f.arguments[..]
        };
        assert!(
            matches!(
                module.types[args[0].ty].inner,
                naga::TypeInner::Scalar(naga::Scalar::U32)
            ),
            "{name}: its argument is a u32"
        );
    }
}

/// The hand-written part of the shader uses the generated names, not the descriptor's bits.
#[test]
fn the_shader_shifts_no_descriptor_bit_by_hand() {
    let shader = include_str!("../shaders/trace.wgsl");
    let code: String = shader
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    for literal in [
        "desc0 >>",
        "desc0 &",
        "desc1 >>",
        "desc1 &",
        "0x8000u",
        "0x10000u",
        "0x80u",
        "0x7fu",
        ") >> 8u) & 0xffu",
        "/ 32u",
        "% 32u",
        ">> 25u",
        "18u, 7u",
        "12u, 6u",
    ] {
        assert!(
            !code.contains(literal),
            "shaders/trace.wgsl restates a descriptor or format bit: `{literal}`"
        );
    }
}
