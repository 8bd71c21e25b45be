// Primary rays on the device: `RayGen::ray` of src/render/camera.rs, in f64 operation for
// operation, rounded to f32 as the host rounds them, so the directions have the host's bits.
// One invocation per pixel and per beam corner; the trace and beam passes read what it writes.
// build.rs compiles this file to SPIR-V with naga (f64 enabled) and marks every float
// operation NoContraction, as it does the trace shader.
//
// `Params` is the trace shader's uniform block (generated from src/interface.rs), of which
// this pass reads width, height, beam_cw and beam_ch.

@group(0) @binding(0) var<uniform> params: Params;
// forward.xyz, right.xyz (times tan(fov/2) * width / height), up.xyz (times tan(fov/2)),
// width, height: the f64 fields of RayGen.
@group(0) @binding(1) var<storage, read> basis: array<f64>;
@group(0) @binding(2) var<storage, read_write> dirs: array<f32>;
@group(0) @binding(3) var<storage, read_write> beam_dirs: array<f32>;

// RayGen::ray_from(column(x), row(y)).dir: normalize((forward + right * sx) + up * sy).
fn dir_at(x: f64, y: f64) -> vec3<f32> {
    let one = f64(1.0);
    let two = f64(2.0);
    let sx = two * x / basis[9] - one;
    let sy = one - two * y / basis[10];
    let cx = basis[0] + basis[3] * sx;
    let cy = basis[1] + basis[4] * sx;
    let cz = basis[2] + basis[5] * sx;
    let vx = cx + basis[6] * sy;
    let vy = cy + basis[7] * sy;
    let vz = cz + basis[8] * sy;
    // glam's normalize: v * (1 / sqrt((x*x + y*y) + z*z)).
    let inv = one / sqrt((vx * vx + vy * vy) + vz * vz);
    return vec3<f32>(f32(vx * inv), f32(vy * inv), f32(vz * inv));
}

@compute @workgroup_size(8, 8)
fn raygen(@builtin(global_invocation_id) gid: vec3<u32>) {
    if gid.x < params.width && gid.y < params.height {
        let d = dir_at(f64(gid.x) + f64(0.5), f64(gid.y) + f64(0.5));
        let i = 3u * (gid.y * params.width + gid.x);
        dirs[i] = d.x;
        dirs[i + 1u] = d.y;
        dirs[i + 2u] = d.z;
    }
    // Beam corners ((i - BEAM_MARGIN) * BEAM_BLOCK, (j - BEAM_MARGIN) * BEAM_BLOCK), as
    // render::beam::corner_coordinate places them.
    if gid.x < params.beam_cw && gid.y < params.beam_ch {
        let m = i32(BEAM_MARGIN * BEAM_BLOCK);
        let d = dir_at(f64(i32(gid.x * BEAM_BLOCK) - m), f64(i32(gid.y * BEAM_BLOCK) - m));
        let j = 3u * (gid.y * params.beam_cw + gid.x);
        beam_dirs[j] = d.x;
        beam_dirs[j + 1u] = d.y;
        beam_dirs[j + 2u] = d.z;
    }
}
