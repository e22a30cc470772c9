// Shared by every pass: workgroup flattening and constants.

const F32_MAX: f32 = 3.40282347e38;
const F32_MIN_NORMAL: f32 = 1.17549435e-38;

// Dispatches larger than one grid dimension come 2-D (see GpuContext::dispatch).
fn flat_group(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.y * nwg.x + wid.x;
}
