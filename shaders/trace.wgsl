// The esvo Vulkan ray caster: the traversal of src/cpu_trace/scalar.rs, statement for statement,
// over the same octree words, plus the beam pass and the colour / normal shading of
// src/render/mod.rs. build.rs compiles this file to SPIR-V with naga and marks every float add,
// subtract, multiply and divide NoContraction, so that no driver fuses `a * b + c` into an FMA
// the CPU does not do (docs/GPU.md lists what makes the two ray casters agree).
//
// One invocation per pixel (or per beam corner), 8x8 invocations per workgroup.

// `Params` (the uniform block), the constants (S_MAX, DIR_EPSILON, PAGE_DWORDS, HIT_WORDS,
// BEAM_BLOCK, NO_ROOT, FLAG_*, HIT_FLAG_*, ATTACH_*, BLOCK_INFO_DWORDS, DXT_*, the descriptor's
// DESCRIPTOR_DWORDS, CHILD_PTR_SHIFT, FAR_BIT, VALID_SHIFT, CONTOUR_PTR_SHIFT, SHIFTED_*_BIT and
// the contour word's CONTOUR_*) and the descriptor accessors (child_ptr, is_far, valid_mask,
// nonleaf_mask, contour_ptr, contour_mask) are declared ahead of this file by build.rs,
// generated from src/interface.rs and src/octree/descriptor.rs, the crate's definitions.

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> dirs: array<f32>;
@group(0) @binding(2) var<storage, read> beam_dirs: array<f32>;
@group(0) @binding(3) var<storage, read_write> beam_t: array<f32>;
@group(0) @binding(4) var<storage, read_write> hits: array<u32>;
// Linear RGB, three floats per pixel (what a frame read back without its hits brings home).
@group(0) @binding(5) var<storage, read_write> colors: array<f32>;
@group(0) @binding(6) var<storage, read> w0: array<u32>;
@group(0) @binding(7) var<storage, read> w1: array<u32>;
@group(0) @binding(8) var<storage, read> w2: array<u32>;
@group(0) @binding(9) var<storage, read> w3: array<u32>;
@group(0) @binding(10) var<storage, read> w4: array<u32>;
@group(0) @binding(11) var<storage, read> w5: array<u32>;
// The frame's sums (COUNT_*: iterations as two dwords, hits, capped rays, the hit range as
// order keys), set by the host before the frame and summed by the trace pass's workgroups.
@group(0) @binding(12) var<storage, read_write> counters: array<atomic<u32>>;

// One octree dword; 0 outside the words (as the CPU kernel's `word`).
fn word(a: u32) -> u32 {
    let c = a >> params.chunk_shift;
    let i = a & ((1u << params.chunk_shift) - 1u);
    switch c {
        case 0u: { if i < arrayLength(&w0) { return w0[i]; } }
        case 1u: { if i < arrayLength(&w1) { return w1[i]; } }
        case 2u: { if i < arrayLength(&w2) { return w2[i]; } }
        case 3u: { if i < arrayLength(&w3) { return w3[i]; } }
        case 4u: { if i < arrayLength(&w4) { return w4[i]; } }
        case 5u: { if i < arrayLength(&w5) { return w5[i]; } }
        default: {}
    }
    return 0u;
}

fn finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) != 0x7f800000u;
}

fn finite3(v: vec3<f32>) -> bool {
    return finite(v.x) && finite(v.y) && finite(v.z);
}

fn clamp_dir(d: f32) -> f32 {
    if abs(d) < DIR_EPSILON {
        return select(DIR_EPSILON, -DIR_EPSILON, (bitcast<u32>(d) >> 31u) != 0u);
    }
    return d;
}

fn exp2i(e: i32) -> f32 {
    return bitcast<f32>(u32(e + 127) << 23u);
}

// Contour::ray_interval_world with the centre relative to the origin (`w = c - o`).
fn contour_interval(value: u32, w: vec3<f32>, size: f32, d: vec3<f32>) -> vec2<f32> {
    let nx = f32(signed_field(value, CONTOUR_NX_SHIFT, CONTOUR_NORMAL_BITS));
    let ny = f32(signed_field(value, CONTOUR_NY_SHIFT, CONTOUR_NORMAL_BITS));
    let nz = f32(signed_field(value, CONTOUR_NZ_SHIFT, CONTOUR_NORMAL_BITS));
    let centre = 0.75 * f32(signed_field(value, CONTOUR_POSITION_SHIFT, CONTOUR_POSITION_BITS));
    let half_w = 0.375 * f32(value >> CONTOUR_THICKNESS_SHIFT);
    let p = vec3<f32>(nx * w.x, ny * w.y, nz * w.z);
    let num = ((p.x + p.y) + p.z) + centre * size;
    let hw = half_w * size
        + SLAB_ROUND_OFF * (((abs(p.x) + abs(p.y)) + abs(p.z)) + SLAB_ROUND_OFF_SIZES * size);
    let den = (nx * d.x + ny * d.y) + nz * d.z;
    if !(finite(num) && finite(hw) && finite(den)) {
        // Only for coordinates beyond ~1e36 (the CPU then evaluates in f64): no narrowing.
        return vec2<f32>(-params.inf, params.inf);
    }
    if den == 0.0 {
        if abs(num) <= hw {
            return vec2<f32>(-params.inf, params.inf);
        }
        return vec2<f32>(params.inf, -params.inf);
    }
    let a = (num - hw) / den;
    let b = (num + hw) / den;
    if den > 0.0 {
        return vec2<f32>(a, b);
    }
    return vec2<f32>(b, a);
}

fn unmirror_lower(p: f32, size: f32) -> f32 {
    return (3.0 - p) - size;
}

struct Hit {
    t: f32,
    pos: vec3<f32>,
    node: u32,
    child: u32,
    level: u32,
    iterations: u32,
    // HIT_FLAG_HIT: hit, HIT_FLAG_CAPPED: reached the iteration cap.
    flags: u32,
}

fn miss(iterations: u32, capped: bool) -> Hit {
    return Hit(0.0, vec3<f32>(0.0), 0xffffffffu, 0u, 0u, iterations,
               select(0u, HIT_FLAG_CAPPED, capped));
}

// `ray_t_min`: where the segment starts (Ray::t_min: the beam's start distance; the origin is
// not moved, so every t has the bits of the ray from 0).
fn traverse(o: vec3<f32>, dir: vec3<f32>, origin_size: f32, dir_size: f32, ray_t_min: f32,
            ray_t_max: f32, contours: bool) -> Hit {
    let root = params.root;
    if root == NO_ROOT {
        return miss(0u, false);
    }
    if !(finite3(o) && finite3(dir)) || ray_t_max != ray_t_max || ray_t_min != ray_t_min {
        return miss(0u, false);
    }
    let d = vec3<f32>(clamp_dir(dir.x), clamp_dir(dir.y), clamp_dir(dir.z));

    let coef = vec3<f32>(1.0 / -abs(d.x), 1.0 / -abs(d.y), 1.0 / -abs(d.z));
    var bias = coef * o;
    var octant_mask = 7u;
    if d.x > 0.0 {
        octant_mask ^= 1u;
        bias.x = 3.0 * coef.x - bias.x;
    }
    if d.y > 0.0 {
        octant_mask ^= 2u;
        bias.y = 3.0 * coef.y - bias.y;
    }
    if d.z > 0.0 {
        octant_mask ^= 4u;
        bias.z = 3.0 * coef.z - bias.z;
    }
    if !finite3(bias) {
        return miss(0u, false);
    }

    let t_lo = 2.0 * coef - bias;
    let t_hi = coef - bias;
    let t_root_min = max(max(t_lo.x, t_lo.y), t_lo.z);
    let t_root_max = min(min(t_hi.x, t_hi.y), t_hi.z);
    var h = t_root_max;
    // Ray::start: t_min above 0, else +0.0.
    var t_min = max(t_root_min, select(0.0, ray_t_min, ray_t_min > 0.0));
    var t_max = min(t_root_max, ray_t_max);
    if t_min > t_max {
        return miss(0u, false);
    }

    var stack_node: array<u32, 23>;
    var stack_t: array<f32, 23>;
    var parent = root;
    var desc0 = 0u;
    var desc1 = 0u;
    var idx = 0u;
    var pos = vec3<f32>(1.0);
    var scale = S_MAX - 1u;
    var scale_exp2 = 0.5;

    let t_mid = 1.5 * coef - bias;
    if t_mid.x > t_min {
        idx ^= 1u;
        pos.x = 1.5;
    }
    if t_mid.y > t_min {
        idx ^= 2u;
        pos.y = 1.5;
    }
    if t_mid.z > t_min {
        idx ^= 4u;
        pos.z = 1.5;
    }

    var iterations = 0u;
    var capped = false;
    var hit = false;
    loop {
        if scale >= S_MAX {
            break;
        }
        if iterations >= params.max_iterations {
            capped = true;
            break;
        }
        iterations += 1u;
        if desc0 == 0u {
            desc0 = word(parent);
            desc1 = word(parent + 1u);  // the descriptor's two dwords
        }

        let t_corner = pos * coef - bias;
        let tc_max = min(min(t_corner.x, t_corner.y), t_corner.z);

        let child_shift = idx ^ octant_mask;
        let child_masks = desc0 << child_shift;
        var pushed = false;
        if (child_masks & SHIFTED_VALID_BIT) != 0u && t_min <= t_max {
            if tc_max * dir_size + origin_size >= scale_exp2 {
                hit = true;
                break;
            }

            var tv_max = min(t_max, tc_max);
            let half_s = scale_exp2 * 0.5;
            let t_center = half_s * coef + t_corner;

            let contour_bits = desc1 << child_shift;
            if contours && (contour_bits & SHIFTED_MASK_BIT) != 0u {
                let rank = countOneBits(contour_bits & (SHIFTED_MASK_BIT - 1u));
                let value = word(parent + contour_ptr(desc1) + rank);
                var lower = pos;
                if (octant_mask & 1u) == 0u { lower.x = unmirror_lower(pos.x, scale_exp2); }
                if (octant_mask & 2u) == 0u { lower.y = unmirror_lower(pos.y, scale_exp2); }
                if (octant_mask & 4u) == 0u { lower.z = unmirror_lower(pos.z, scale_exp2); }
                let w = vec3<f32>((lower.x - o.x) + half_s, (lower.y - o.y) + half_s,
                                  (lower.z - o.z) + half_s);
                let span = contour_interval(value, w, scale_exp2, d);
                // Comparisons, as the CPU kernels (max/min leave the sign of a zero open).
                if span.x > t_min { t_min = span.x; }
                if span.y < tv_max { tv_max = span.y; }
            }

            if t_min <= tv_max {
                if (child_masks & SHIFTED_MASK_BIT) == 0u {
                    hit = true;
                    break;
                }

                // PUSH
                if tc_max < h {
                    stack_node[scale] = parent;
                    stack_t[scale] = t_max;
                }
                h = tc_max;

                var ofs = child_ptr(desc0);
                if is_far(desc0) {
                    ofs = word(parent + ofs * DESCRIPTOR_DWORDS);
                }
                ofs = ofs + countOneBits(child_masks & (SHIFTED_MASK_BIT - 1u));
                parent = parent + ofs * DESCRIPTOR_DWORDS;

                idx = 0u;
                scale -= 1u;
                scale_exp2 = half_s;
                if t_center.x > t_min {
                    idx ^= 1u;
                    pos.x += scale_exp2;
                }
                if t_center.y > t_min {
                    idx ^= 2u;
                    pos.y += scale_exp2;
                }
                if t_center.z > t_min {
                    idx ^= 4u;
                    pos.z += scale_exp2;
                }
                t_max = tv_max;
                desc0 = 0u;
                pushed = true;
            }
        }
        if pushed {
            continue;
        }

        // ADVANCE
        var step_mask = 0u;
        if t_corner.x <= tc_max {
            step_mask ^= 1u;
            pos.x -= scale_exp2;
        }
        if t_corner.y <= tc_max {
            step_mask ^= 2u;
            pos.y -= scale_exp2;
        }
        if t_corner.z <= tc_max {
            step_mask ^= 4u;
            pos.z -= scale_exp2;
        }
        t_min = tc_max;
        idx ^= step_mask;

        if (idx & step_mask) != 0u {
            // POP
            var differing = 0u;
            if (step_mask & 1u) != 0u {
                differing |= bitcast<u32>(pos.x) ^ bitcast<u32>(pos.x + scale_exp2);
            }
            if (step_mask & 2u) != 0u {
                differing |= bitcast<u32>(pos.y) ^ bitcast<u32>(pos.y + scale_exp2);
            }
            if (step_mask & 4u) != 0u {
                differing |= bitcast<u32>(pos.z) ^ bitcast<u32>(pos.z + scale_exp2);
            }
            scale = 31u - countLeadingZeros(differing);
            if scale >= S_MAX {
                break;
            }
            scale_exp2 = bitcast<f32>((scale + 127u - S_MAX) << 23u);

            parent = stack_node[scale];
            t_max = stack_t[scale];

            let shx = bitcast<u32>(pos.x) >> scale;
            let shy = bitcast<u32>(pos.y) >> scale;
            let shz = bitcast<u32>(pos.z) >> scale;
            pos = vec3<f32>(bitcast<f32>(shx << scale), bitcast<f32>(shy << scale),
                            bitcast<f32>(shz << scale));
            idx = (shx & 1u) | ((shy & 1u) << 1u) | ((shz & 1u) << 2u);

            h = 0.0;
            desc0 = 0u;
        }
    }

    if !hit {
        return miss(iterations, capped);
    }

    if (octant_mask & 1u) == 0u { pos.x = unmirror_lower(pos.x, scale_exp2); }
    if (octant_mask & 2u) == 0u { pos.y = unmirror_lower(pos.y, scale_exp2); }
    if (octant_mask & 4u) == 0u { pos.z = unmirror_lower(pos.z, scale_exp2); }
    let p = o + t_min * dir;
    let lo = pos + vec3<f32>(DIR_EPSILON);
    let hi = pos + vec3<f32>(scale_exp2 - DIR_EPSILON);
    let hit_pos = vec3<f32>(min(max(p.x, lo.x), hi.x), min(max(p.y, lo.y), hi.y),
                            min(max(p.z, lo.z), hi.z));
    return Hit(t_min, hit_pos, parent, idx ^ octant_mask ^ 7u, S_MAX - scale, iterations,
               HIT_FLAG_HIT);
}

// ---------------------------------------------------------------------------------------------
// Attributes (Octree::voxel_attributes) and shading (render::shade)
// ---------------------------------------------------------------------------------------------

fn srgb_decode(b: u32) -> f32 {
    let e = params.srgb[(b >> 2u) & 63u];
    switch b & 3u {
        case 0u: { return e.x; }
        case 1u: { return e.y; }
        case 2u: { return e.z; }
        default: { return e.w; }
    }
}

// Normal word -> integer vector in units of 2^-14 (dxt::normal_units).
fn normal_units(v: u32) -> vec3<i32> {
    let a = min(field(v, NORMAL_AXIS_SHIFT, NORMAL_AXIS_BITS), 2u);
    let u = signed_field(v, NORMAL_U_SHIFT, NORMAL_U_BITS);
    let w = signed_field(v, NORMAL_V_SHIFT, NORMAL_V_BITS);
    let m = select(NORMAL_ONE, -NORMAL_ONE, (v >> NORMAL_SIGN_SHIFT) != 0u);
    if a == 0u {
        return vec3<i32>(m, u, 2 * w);
    }
    if a == 1u {
        return vec3<i32>(2 * w, m, u);
    }
    return vec3<i32>(u, 2 * w, m);
}

// Exact integer vector -> unit f32 vector: len2 = (x*x + y*y) + z*z, n * (1 / sqrt(len2)).
// Returns a zero vector for the zero vector.
fn normalize_units(r: vec3<i32>) -> vec3<f32> {
    let x = f32(r.x);
    let y = f32(r.y);
    let z = f32(r.z);
    let len2 = (x * x + y * y) + z * z;
    if len2 == 0.0 {
        return vec3<f32>(0.0);
    }
    let inv = 1.0 / sqrt(len2);
    return vec3<f32>(x * inv, y * inv, z * inv);
}

fn decode_normal(v: u32) -> vec3<f32> {
    let n = normalize_units(normal_units(v));
    if n.x == 0.0 && n.y == 0.0 && n.z == 0.0 {
        return vec3<f32>(0.0, 0.0, 1.0);
    }
    return n;
}

// One 16-bit axis field -> integer units of 2^-14 (dxt::axis_units).
fn axis_units(hf: u32) -> vec3<i32> {
    let s = 2 << field(hf, 0u, AXIS_EXP_BITS);
    return vec3<i32>(signed_field(hf, AXIS_QX_SHIFT, AXIS_Q_BITS) * s,
                     signed_field(hf, AXIS_QY_SHIFT, AXIS_Q_BITS) * s,
                     signed_field(hf, AXIS_QZ_SHIFT, AXIS_Q_BITS) * s);
}

fn expand_565(c: u32) -> vec3<u32> {
    return vec3<u32>(widen(field(c, R565_SHIFT, R565_BITS), R565_BITS),
                     widen(field(c, G565_SHIFT, G565_BITS), G565_BITS),
                     widen(field(c, B565_SHIFT, B565_BITS), B565_BITS));
}

fn palette(e0: vec3<u32>, e1: vec3<u32>, i: u32) -> vec3<u32> {
    switch i {
        case 0u: { return e0; }
        case 1u: { return e1; }
        case 2u: { return (2u * e0 + e1 + vec3<u32>(1u)) / 3u; }
        default: { return (e0 + 2u * e1 + vec3<u32>(1u)) / 3u; }
    }
}

// R, G, B of a colour word (dxt::decode_color).
fn color_rgb(w: u32) -> vec3<u32> {
    return vec3<u32>(field(w, 0u, CHANNEL_BITS), field(w, CHANNEL_BITS, CHANNEL_BITS),
                     field(w, 2u * CHANNEL_BITS, CHANNEL_BITS));
}

struct Attr {
    ok: bool,
    rgb: vec3<u32>,
    n: vec3<f32>,
}

fn attachment(info: u32, kind: u32) -> u32 {
    // The validator bounds the table; the same bound holds the loop on any words.
    let n = min(word(info + INFO_ATTACHMENTS), MAX_ATTACHMENTS);
    for (var j = 0u; j < n; j += 1u) {
        let e = info + BLOCK_INFO_DWORDS + ATTACH_ENTRY_DWORDS * j;
        if word(e) == kind {
            return info + word(e + 1u);
        }
    }
    return 0xffffffffu;
}

fn voxel_attributes(addr: u32, c: u32) -> Attr {
    var out = Attr(false, vec3<u32>(255u), vec3<f32>(0.0));
    if params.attributes == 0u {
        return out;
    }
    let page = addr & ~(PAGE_DWORDS - 1u);
    let info = page + word(page);
    let node_dwords = word(info + INFO_BACK);
    let start = info - node_dwords;
    let uniform = params.attributes >= 3u;
    let uc = params.uniform_color;
    if params.attributes == 1u || params.attributes == 3u {
        let pool = attachment(info, select(ATTACH_DXT, ATTACH_NORMAL_DXT, uniform));
        if pool == 0xffffffffu {
            return out;
        }
        // Octree::dxt_texel: the line table's texel position at the start of the descriptor's
        // line of qword slots, advanced over the descriptors before it in the line.
        let rel = addr - start;
        let line = rel / DXT_LINE_DWORDS;
        let slot = (rel % DXT_LINE_DWORDS) / DESCRIPTOR_DWORDS;
        let entry = pool + DXT_LINE_ENTRY_DWORDS * line;
        var t = word(entry);
        let codes = word(entry + 1u);
        let line_addr = addr - DESCRIPTOR_DWORDS * slot;
        for (var s = 0u; s <= slot; s += 1u) {
            let code = field(codes, DXT_SLOT_BITS * s, DXT_SLOT_BITS);
            if code == DXT_SLOT_GROUP {
                t = (t + BLOCK_TEXELS - 1u) & ~(BLOCK_TEXELS - 1u);
            }
            if s < slot && code != DXT_SLOT_NONE {
                t = t + countOneBits(valid_mask(word(line_addr + DESCRIPTOR_DWORDS * s)));
            }
        }
        let valid = valid_mask(word(addr));
        t = t + countOneBits(valid & ((1u << c) - 1u));
        let texel = t % BLOCK_TEXELS;
        let lines = (node_dwords + DXT_LINE_DWORDS - 1u) / DXT_LINE_DWORDS;
        let blocks = pool + DXT_LINE_ENTRY_DWORDS * lines;
        // n: the block's normal half (the whole block of a normal-only pool).
        var n = blocks + t / BLOCK_TEXELS * NORMAL_HALF_DWORDS;
        if uniform {
            out.rgb = color_rgb(uc);
        } else {
            let b = blocks + t / BLOCK_TEXELS * BLOCK_DWORDS;
            n = b + COLOR_HALF_DWORDS;
            let ends = word(b + COLOR_ENDS);
            let e0 = expand_565(field(ends, 0u, HALF_WORD_BITS));
            let e1 = expand_565(field(ends, HALF_WORD_BITS, HALF_WORD_BITS));
            out.rgb = palette(e0, e1, field(word(b + COLOR_INDEX), INDEX_BITS * texel, INDEX_BITS));
        }
        let iu = field(word(n + NORMAL_U_INDEX), INDEX_BITS * texel, INDEX_BITS);
        let iv = field(word(n + NORMAL_V_INDEX), INDEX_BITS * texel, INDEX_BITS);
        let base = word(n + NORMAL_BASE);
        let axes = word(n + NORMAL_AXES);
        let bu = normal_units(base);
        let u = axis_units(field(axes, 0u, HALF_WORD_BITS));
        let v = axis_units(field(axes, HALF_WORD_BITS, HALF_WORD_BITS));
        let ku = 2 * i32(iu) - 3;
        let kv = 2 * i32(iv) - 3;
        let r = 3 * bu + ku * u + kv * v;
        var nn = normalize_units(r);
        if nn.x == 0.0 && nn.y == 0.0 && nn.z == 0.0 {
            nn = decode_normal(base);
        }
        out.n = nn;
        out.ok = true;
        return out;
    }
    let pool = attachment(info, select(ATTACH_RAW, ATTACH_NORMAL_RAW, uniform));
    if pool == 0xffffffffu {
        return out;
    }
    // The raw pool: one offset per qword slot of the node area, then the values (colour and
    // normal words per voxel, or the normal word alone when the colour is uniform).
    let slots = node_dwords / DESCRIPTOR_DWORDS;
    let off = word(pool + (addr - start) / DESCRIPTOR_DWORDS);
    let valid = valid_mask(word(addr));
    let rank = countOneBits(valid & ((1u << c) - 1u));
    if uniform {
        out.rgb = color_rgb(uc);
        out.n = decode_normal(word(pool + slots + off + rank));
    } else {
        let at = pool + slots + RAW_VALUE_DWORDS * (off + rank);
        out.rgb = color_rgb(word(at));
        out.n = decode_normal(word(at + 1u));
    }
    out.ok = true;
    return out;
}

// render::shade's heat(v): blue, cyan, green, yellow, red over 0..1.
fn heat(x: f32) -> vec3<f32> {
    let v = clamp(x, 0.0, 1.0);
    return vec3<f32>(clamp(1.5 - abs(4.0 * v - 3.0), 0.0, 1.0),
                     clamp(1.5 - abs(4.0 * v - 2.0), 0.0, 1.0),
                     clamp(1.5 - abs(4.0 * v - 1.0), 0.0, 1.0));
}

// The colour of a pixel whose colours the trace pass makes (all modes but depth, which needs
// the frame's hit range: the `depth` pass).
fn shade(r: Hit, d: vec3<f32>) -> vec3<f32> {
    if (r.flags & HIT_FLAG_HIT) == 0u {
        return vec3<f32>(0.05, 0.06, 0.09);
    }
    if (params.flags & FLAG_ITERATION_COLORS) != 0u {
        return heat(f32(r.iterations) / 100.0);
    }
    if (params.flags & FLAG_LEVEL_COLORS) != 0u {
        return heat(f32(r.level) / 16.0);
    }
    var a = voxel_attributes(r.node, r.child);
    if !a.ok {
        a.rgb = vec3<u32>(255u);
        a.n = -d;
    }
    if (params.flags & FLAG_NORMAL_COLORS) != 0u {
        let c = a.n * 0.5 + vec3<f32>(0.5);
        let b = vec3<u32>(clamp(c * 255.0, vec3<f32>(0.0), vec3<f32>(255.0)));
        return vec3<f32>(srgb_decode(b.x), srgb_decode(b.y), srgb_decode(b.z));
    }
    let nd = -d;
    let l = 0.15 + 0.85 * abs((a.n.x * nd.x + a.n.y * nd.y) + a.n.z * nd.z);
    return vec3<f32>(srgb_decode(a.rgb.x) * l, srgb_decode(a.rgb.y) * l,
                     srgb_decode(a.rgb.z) * l);
}

fn put_color(i: u32, c: vec3<f32>) {
    colors[3u * i] = c.x;
    colors[3u * i + 1u] = c.y;
    colors[3u * i + 2u] = c.z;
}

// interface::order_key: unsigned order of the keys is the order of the floats.
fn order_key(x: f32) -> u32 {
    let b = bitcast<u32>(x);
    if (b >> 31u) != 0u {
        return ~b;
    }
    return b | 0x80000000u;
}

fn from_order_key(k: u32) -> f32 {
    if (k >> 31u) != 0u {
        return bitcast<f32>(k & 0x7fffffffu);
    }
    return bitcast<f32>(~k);
}

// ---------------------------------------------------------------------------------------------
// Entry points
// ---------------------------------------------------------------------------------------------

// Beam pass: the hit distance of each beam corner's ray (render::beam): +inf where it misses,
// 0 where it reached the iteration cap.
@compute @workgroup_size(8, 8)
fn beam(@builtin(global_invocation_id) gid: vec3<u32>) {
    if gid.x >= params.beam_cw || gid.y >= params.beam_ch {
        return;
    }
    let j = gid.y * params.beam_cw + gid.x;
    let d = vec3<f32>(beam_dirs[3u * j], beam_dirs[3u * j + 1u], beam_dirs[3u * j + 2u]);
    let r = traverse(params.origin, d, 0.0, params.beam_dir_size, 0.0, params.inf, false);
    var t = params.inf;
    if (r.flags & HIT_FLAG_HIT) != 0u {
        t = r.t;
    } else if (r.flags & HIT_FLAG_CAPPED) != 0u {
        t = 0.0;
    }
    beam_t[j] = t;
}

// A beam block's start (render::beam::block_starts): the least corner distance over its
// window, times beam_scale; 0 for a block beyond every window's reach.
fn block_start(bx: u32, by: u32) -> f32 {
    let dx = i32(2u * (bx * BEAM_BLOCK) + BEAM_BLOCK) - i32(params.width);
    let dy = i32(2u * (by * BEAM_BLOCK) + BEAM_BLOCK) - i32(params.height);
    let d2 = u32(dx * dx) + u32(dy * dy);
    var n = 0u;
    for (var k = 1u; k <= BEAM_MARGIN; k++) {
        if d2 < params.beam_reach[k] {
            n = k;
            break;
        }
    }
    if n == 0u {
        return 0.0;
    }
    let cw = params.beam_cw;
    let i0 = bx + BEAM_MARGIN - n;
    let j0 = by + BEAM_MARGIN - n;
    var m = params.inf;
    for (var j = j0; j < j0 + 2u * n + 2u; j++) {
        for (var i = i0; i < i0 + 2u * n + 2u; i++) {
            let v = beam_t[j * cw + i];
            if v < m {
                m = v;
            }
        }
    }
    return m * params.beam_scale;
}

// The frame: one ray per pixel centre, started at its beam block's distance when the beam ran.
@compute @workgroup_size(8, 8)
fn trace(@builtin(global_invocation_id) gid: vec3<u32>) {
    if gid.x >= params.width || gid.y >= params.height {
        return;
    }
    let i = gid.y * params.width + gid.x;
    let d = vec3<f32>(dirs[3u * i], dirs[3u * i + 1u], dirs[3u * i + 2u]);
    var t0 = 0.0;
    if (params.flags & FLAG_BEAM) != 0u {
        t0 = block_start(gid.x / BEAM_BLOCK, gid.y / BEAM_BLOCK);
    }
    var r = miss(0u, false);
    if finite(t0) {
        r = traverse(params.origin, d, params.origin_size, params.dir_size, t0, params.t_max,
                     (params.flags & FLAG_CONTOURS) != 0u);
    }
    let base = HIT_WORDS * i;
    hits[base] = bitcast<u32>(r.t);
    hits[base + 1u] = bitcast<u32>(r.pos.x);
    hits[base + 2u] = bitcast<u32>(r.pos.y);
    hits[base + 3u] = bitcast<u32>(r.pos.z);
    hits[base + 4u] = r.node;
    hits[base + 5u] = r.child | (r.level << 8u);
    hits[base + 6u] = r.iterations;
    hits[base + 7u] = r.flags;
    if (params.flags & (FLAG_COLORS | FLAG_DEPTH_COLORS)) == FLAG_COLORS {
        put_color(i, shade(r, d));
    }
}

// The frame's counters, after the trace pass: each workgroup takes 64 x COUNT_CHUNK
// consecutive pixels, each invocation every 64th of them from its own (neighbours read
// neighbours), sums their hit records (at most COUNT_CHUNK x max_iterations: no wrap) and adds
// its sums to `counters` once. Integer sums, so the order the invocations run in does not
// matter. (Summing in the trace pass would need workgroup barriers there, which cost lavapipe
// a fifth of its trace time.)
@compute @workgroup_size(8, 8)
fn count(@builtin(workgroup_id) wid: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let n = params.width * params.height;
    let first = wid.x * 64u * COUNT_CHUNK + lid;
    if first >= n {
        return;
    }
    let end = min(wid.x * 64u * COUNT_CHUNK + 64u * COUNT_CHUNK, n);
    var iterations = 0u;
    var hit_count = 0u;
    var capped = 0u;
    var t_min = 0xffffffffu;
    var t_max = 0u;
    for (var i = first; i < end; i += 64u) {
        let base = HIT_WORDS * i;
        let flags = hits[base + 7u];
        iterations += hits[base + 6u];
        if (flags & HIT_FLAG_CAPPED) != 0u {
            capped += 1u;
        }
        if (flags & HIT_FLAG_HIT) != 0u {
            hit_count += 1u;
            let k = order_key(bitcast<f32>(hits[base]));
            t_min = min(t_min, k);
            t_max = max(t_max, k);
        }
    }
    let before = atomicAdd(&counters[COUNT_ITERATIONS_LO], iterations);
    if before + iterations < before {
        atomicAdd(&counters[COUNT_ITERATIONS_HI], 1u);
    }
    atomicAdd(&counters[COUNT_HITS], hit_count);
    atomicAdd(&counters[COUNT_CAPPED], capped);
    atomicMin(&counters[COUNT_T_MIN], t_min);
    atomicMax(&counters[COUNT_T_MAX], t_max);
}

// The depth grey (render::shade's depth_gray) of every pixel, after the trace pass: near white,
// far dark, over the frame's hit range in `counters`.
@compute @workgroup_size(8, 8)
fn depth(@builtin(global_invocation_id) gid: vec3<u32>) {
    if gid.x >= params.width || gid.y >= params.height {
        return;
    }
    let i = gid.y * params.width + gid.x;
    let base = HIT_WORDS * i;
    if (hits[base + 7u] & HIT_FLAG_HIT) == 0u {
        put_color(i, vec3<f32>(0.05, 0.06, 0.09));
        return;
    }
    let t = bitcast<f32>(hits[base]);
    let t_min = from_order_key(atomicLoad(&counters[COUNT_T_MIN]));
    let t_max = from_order_key(atomicLoad(&counters[COUNT_T_MAX]));
    var v = 1.0;
    if t_max > t_min {
        v = 1.0 - (t - t_min) / (t_max - t_min);
    }
    put_color(i, vec3<f32>(v * v));
}
