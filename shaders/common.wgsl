// Shared by every pass: workgroup flattening and constants.

const F32_MAX: f32 = 3.40282347e38;
const F32_MIN_NORMAL: f32 = 1.17549435e-38;

// Dispatches larger than one grid dimension come 2-D (see GpuContext::dispatch).
fn flat_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.y * nwg.x + wid.x;
}

// Order-preserving map of f32 onto u32 (for atomic min/max of floats;
// exact, so the result does not depend on thread order). No NaN here.
fn to_ordered(f: f32) -> u32 {
    let b = bitcast<u32>(f);
    return select(b | 0x80000000u, ~b, (b & 0x80000000u) != 0u);
}

fn from_ordered(u: u32) -> f32 {
    return bitcast<f32>(select(~u, u & 0x7fffffffu, (u & 0x80000000u) != 0u));
}
