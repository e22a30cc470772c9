// Triangle centroids, the same arithmetic as `builder::bounds::centroid` on
// the CPU. Needs `tris: array<f32>` (9 floats a triangle) in the including
// shader.

fn vertex(t: u32, k: u32) -> vec3<f32> {
    let b = t * 9u + k * 3u;
    return vec3<f32>(tris[b], tris[b + 1u], tris[b + 2u]);
}

// AABB centre; clamped so huge coordinates stay finite, and values below the
// smallest normal flushed to +0 so a GPU that flushes denormals agrees with
// the CPU (this also turns -0 into +0).
fn centroid(t: u32) -> vec3<f32> {
    let a = vertex(t, 0u);
    let b = vertex(t, 1u);
    let c = vertex(t, 2u);
    let lo = min(min(a, b), c);
    let hi = max(max(a, b), c);
    let m = clamp((lo + hi) * 0.5, vec3<f32>(-F32_MAX), vec3<f32>(F32_MAX));
    return select(m, vec3<f32>(0.0), abs(m) < vec3<f32>(F32_MIN_NORMAL));
}
