// The layouts that several passes share with the host, declared once.
// Each struct is the twin of a Rust #[repr(C)] type, named beside it;
// tests/shaders.rs checks size, member names and offsets of both against
// the registry in src/gpu/layout.rs. A pass's own layouts (its Params,
// sbvh's Ref/Task/Decision, ...) stay in its shader, registered there.

// crate::bvh::Node: a block's or the top tree's node. count == 0: inner,
// children at first and first + 1; count > 0: leaf over count triangles.
struct Node {
    min: vec3<f32>,
    first: u32,
    max: vec3<f32>,
    count: u32,
}

// crate::bvh::BlockTriangle: a block's triangle in leaf order, with its
// original id; three 16-byte rows.
struct BlockTriangle {
    v0: vec3<f32>,
    id: u32,
    v1: vec3<f32>,
    _pad1: u32,
    v2: vec3<f32>,
    _pad2: u32,
}

// crate::builder::bounds::GpuBox: a box, its corners in xyz (w unused, 0):
// the centroid bounds (bounds.wgsl) and the block boxes (top.wgsl).
struct GpuBox {
    min: vec4<f32>,
    max: vec4<f32>,
}

// crate::trace::Ray: the ray file's record.
struct Ray {
    origin: vec3<f32>,
    tmin: f32,
    dir: vec3<f32>,
    tmax: f32,
}

// crate::trace::Hit: the hit file's record; tri 0xffffffff on a miss.
struct Hit {
    t: f32,
    tri: u32,
    u: f32,
    v: f32,
}
