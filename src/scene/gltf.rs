//! glTF 2.0 (`.gltf` with its buffers, or `.glb`), geometry only.
//!
//! Every mesh instance of the default scene (or of the first scene when no
//! default is named) is loaded in world space, node transforms applied.
//!
//! **Triangle ids.** The scene's root nodes in order, depth-first; a
//! node's own mesh primitives (in order, indices in order) come before its
//! children's. Triangle strips and fans are unrolled into triangles in
//! order; point and line primitives contribute none. A triangle list's
//! incomplete last triangle, or a strip or fan of one or two vertices,
//! counts as a skipped face ([`DropStats::skipped_faces`](super::DropStats)).
//!
//! **Files read.** The scene file and its buffers, nothing else (images
//! are never read, so missing textures cannot stop a load). A buffer `uri`
//! is either a `data:` URI (base64) or a relative path (percent-decoded,
//! `\` read as `/`) that must resolve, `..` and symlinks followed, to a
//! regular file inside the folder of the scene file as named; an absolute
//! path, any scheme but `data:` (`file:`, `http:`, a drive letter) and a
//! path that leaves the folder are refused with an error naming the buffer
//! and its uri. A buffer file is read once, up to the largest `byteLength`
//! of the buffers naming it (by any path or, on Unix, hard link). A `.gltf`
//! may have at most [`MAX_GLTF_JSON_BYTES`], a `.glb` what its header says
//! (at most 4 GiB) with a JSON chunk of at most [`MAX_GLTF_JSON_BYTES`],
//! JSON nested at most 128 deep (serde_json's limit).
//!
//! **JSON size.** A parsed object can take 75 times the bytes of its text
//! (`{}` becomes a 224-byte node), so before the JSON is parsed one pass
//! counts its objects, object members and array elements outside strings
//! (the numbers of `children`, `matrix`, `translation`, `rotation`,
//! `scale`, `weights` and `joints` arrays aside: they parse into 4 bytes or
//! less) and refuses more than [`LoadOptions::max_gltf_json_items`]
//! (default [`GLTF_MAX_JSON_ITEMS`](super::GLTF_MAX_JSON_ITEMS), 6 Mi), with
//! the count. None of them parses into more than about 150 bytes, so the
//! parsed document stays within about 1 GiB, plus its strings.
//!
//! **Instancing.** Before any buffer is read, the triangles the scene would
//! make are counted over the node graph (a node reached by two paths counts
//! twice) and a scene past [`LoadOptions::max_triangles`] is refused, with
//! the count. So is a node graph whose walk (node instances with a triangle
//! below them, and the child links scanned there) takes more steps than its
//! nodes and links plus 16 per triangle placed; subtrees without triangles
//! are not walked. Skipped faces are counted in the same pass (each mesh's
//! skipped faces times its instances, saturating), not walked: a primitive
//! that makes no triangle is only checked, once, however often it is placed.
//!
//! **Accessors** are read here, not by the gltf crate, after every field
//! used is checked: a `byteStride` must be a multiple of 4 from 4 to 252
//! and at least the element size; accessors lie inside their views, views
//! inside their buffers; sparse accessors need 1 to `count` indices, strictly
//! increasing and below `count`, from views without a stride. An accessor
//! without a `bufferView` (all zeros by the spec) is refused. Nothing is
//! decoded ahead: each index, and each vertex an index names, is read from
//! the buffer when a triangle needs it (a sparse substitute found by binary
//! search), so a primitive instance costs what its triangles cost, whatever
//! its accessors' counts, and no accessor is held in memory. (An instance
//! whose vertices are at most three per triangle has them placed once.)
//! Sparse indices are checked once per run of index bytes, and the runs
//! checked may hold at most as many bytes as the buffers.
//!
//! **Errors.** Indices past the vertex count, missing buffers, cycles in the
//! node graph, non-float positions and required extensions that change
//! geometry (e.g. `KHR_draco_mesh_compression`) each give an error naming
//! the problem.

use super::{Fault, LoadOptions, MAX_TRIANGLE_IDS, SceneBuilder};
use crate::error::{Error, Result};
use glam::{Mat4, Vec3};
use gltf::json::accessor::{ComponentType, GenericComponentType, IndexComponentType, Type};
use gltf::json::mesh::{Mode, Semantic};
use gltf::json::validation::Checked;
use gltf::json::{self, Root};
use std::borrow::Cow;
use std::cmp::Ordering;
use std::collections::{HashMap, HashSet};
use std::io::Read;
use std::path::{Component, Path, PathBuf};
use std::rc::Rc;

/// Node-graph walk steps allowed per triangle placed, beyond the graph's
/// own nodes and links (module docs, **Instancing**).
const WALK_STEPS_PER_TRIANGLE: u64 = 16;

/// Largest glTF JSON read (a `.gltf` file, a `.glb`'s JSON chunk): 256 MiB.
/// Buffers belong in `.bin` files or a `.glb`; this bounds what a file
/// without end can take, and what the parsed document's strings and packed
/// number arrays can (at most about 3 times the text).
pub const MAX_GLTF_JSON_BYTES: u64 = 256 << 20;

/// Required extensions that do not change positions or indices, so a
/// geometry-only load may ignore them.
const HARMLESS_EXTENSIONS: &[&str] = &[
    "KHR_materials_clearcoat",
    "KHR_materials_emissive_strength",
    "KHR_materials_ior",
    "KHR_materials_iridescence",
    "KHR_materials_sheen",
    "KHR_materials_specular",
    "KHR_materials_transmission",
    "KHR_materials_unlit",
    "KHR_materials_variants",
    "KHR_materials_volume",
    "KHR_materials_pbrSpecularGlossiness",
    "KHR_texture_transform",
    "KHR_texture_basisu",
    "EXT_texture_webp",
    "KHR_lights_punctual",
];

/// Loads a glTF file into `out`.
pub fn load(path: &Path, options: &LoadOptions, out: &mut SceneBuilder) -> Result<()> {
    let err = |what: String| Error::mesh(path, what);
    let bytes = super::reader::read_all(path, options.max_gzip_ratio, &file_limit)?;
    let (json_bytes, bin) = split_glb(&bytes).map_err(err)?;
    if json_bytes.len() as u64 > MAX_GLTF_JSON_BYTES {
        return Err(err(format!(
            "GLB's JSON chunk has {} bytes, more than {MAX_GLTF_JSON_BYTES} (the most a glTF's JSON may have)",
            json_bytes.len()
        )));
    }
    // Counted before it is parsed: a parsed object can take ~75 times the
    // bytes of its text (`{}` becomes a 224-byte node).
    let items = json_items(json_bytes);
    if items > options.max_gltf_json_items {
        return Err(err(format!(
            "JSON has {items} objects, members and array elements, more than {} (LoadOptions::max_gltf_json_items)",
            options.max_gltf_json_items
        )));
    }
    // Validation is done here, field by field, so that one unsupported
    // extension gives its own message rather than a list of JSON paths.
    let root = Root::from_slice(json_bytes).map_err(|e| err(format!("not a valid glTF file: {e}")))?;
    for ext in &root.extensions_required {
        if !HARMLESS_EXTENSIONS.contains(&ext.as_str()) {
            return Err(err(format!("requires the unsupported extension {ext}")));
        }
    }
    check_references(&root).map_err(err)?;
    let scene = match root.scene {
        Some(s) => s.value(),
        None if !root.scenes.is_empty() => 0,
        None => return Ok(()),
    };
    let roots: Vec<usize> = root.scenes[scene].nodes.iter().map(|n| n.value()).collect();
    // Nothing is read before the scene is known to fit.
    let plan = plan(&root, &roots).map_err(err)?;
    let max = out.max_triangles();
    if plan.triangles > max.saturating_sub(out.input_triangles()) as u128 {
        let what = format!(
            "the node graph places {} triangles (instances included), more than {max}",
            plan.triangles
        );
        return Err(if max == MAX_TRIANGLE_IDS {
            err(format!("{what} (32-bit triangle ids)"))
        } else {
            Error::triangle_cap(path, what, max)
        });
    }
    let links: usize = root.nodes.iter().map(|n| n.children.as_ref().map_or(0, |c| c.len())).sum();
    let steps = WALK_STEPS_PER_TRIANGLE as u128;
    if plan.walk > (root.nodes.len() + links) as u128 + steps.saturating_mul(plan.triangles) {
        return Err(err(format!(
            "walking the node graph takes {} steps (node instances and their child links), more than its {} nodes and {links} links plus {steps} per triangle it places ({} triangles)",
            plan.walk,
            root.nodes.len(),
            plan.triangles
        )));
    }
    let buffers = load_buffers(path, &root, bin, out)?;
    out.hold(bytes.len() as u64 + buffers.iter().map(|(b, _)| b.len() as u64).sum::<u64>());
    let buffers: Vec<&[u8]> = buffers.iter().map(|(b, len)| &b[..*len]).collect();
    let mut acc = Accessors::new(&root, &buffers);
    let fault = |m: usize, j: usize| {
        move |f: Fault| match f {
            Fault::What(what) => err(format!("mesh {m} primitive {j}: {what}")),
            Fault::Scene(e) => e,
        }
    };
    // Primitives that make no triangle are not walked; their skipped faces
    // are counted (the plan's sum over instances), and each is checked once.
    for (m, mesh) in root.meshes.iter().enumerate().filter(|&(m, _)| plan.mesh_uses[m] > 0) {
        for (j, p) in mesh.primitives.iter().enumerate() {
            if let (0, 1..) = primitive_faces(&root, p) {
                let mut none = SceneBuilder::new();
                primitive(&mut acc, p, Mat4::IDENTITY, &mut none).map_err(fault(m, j))?;
            }
        }
    }
    out.skip_faces(u64::try_from(plan.skipped).unwrap_or(u64::MAX));
    // Depth-first with an explicit stack (children pushed in reverse, so
    // popped in order): a chain of nodes as deep as the file is long must
    // not overflow the call stack. The plan has ruled out cycles.
    let mut stack: Vec<(usize, Mat4)> = Vec::new();
    for &r in roots.iter().filter(|&&r| plan.tris[r] > 0) {
        stack.push((r, Mat4::IDENTITY));
        while let Some((n, parent)) = stack.pop() {
            let node = &root.nodes[n];
            let world = parent * local_matrix(node);
            if let Some(m) = node.mesh.map(|m| m.value()) {
                for (j, p) in root.meshes[m].primitives.iter().enumerate() {
                    if primitive_faces(&root, p).0 > 0 {
                        primitive(&mut acc, p, world, out).map_err(fault(m, j))?;
                    }
                }
            }
            for c in node.children.iter().flatten().rev() {
                if plan.tris[c.value()] > 0 {
                    stack.push((c.value(), world));
                }
            }
        }
    }
    Ok(())
}

/// Keys whose arrays the parsed document keeps as 4-byte numbers or inline
/// (node children and transforms, morph weights, skin joints): their
/// number elements are not counted by [`json_items`]. (Any other element
/// there is a type error, which stops the parse where it stands.)
const PACKED_ARRAYS: &[&[u8]] =
    &[b"children", b"matrix", b"translation", b"rotation", b"scale", b"weights", b"joints"];

/// The objects, object members and array elements of `json`, outside
/// strings, except the number elements of [`PACKED_ARRAYS`]: what bounds
/// the memory of the parsed document (module docs). One pass; malformed
/// JSON gives some count, and serde_json the error.
fn json_items(json: &[u8]) -> u64 {
    // Open containers: b'{', b'[' or b'(' (a packed array); past 256 levels
    // (serde_json stops at 128) only the depth is kept, and every comma and
    // colon there counts.
    const LEVELS: usize = 256;
    let mut stack: Vec<u8> = Vec::with_capacity(LEVELS);
    let (mut deep, mut items) = (0u64, 0u64);
    // The last string (a key, when a colon follows), whether the last
    // token was a colon, and whether an array was just opened.
    let (mut key, mut colon, mut opened): (&[u8], bool, bool) = (b"", false, false);
    let mut i = 0;
    while i < json.len() {
        let c = json[i];
        if matches!(c, b' ' | b'\t' | b'\n' | b'\r') {
            i += 1;
            continue;
        }
        let top = if deep > 0 { b'?' } else { stack.last().copied().unwrap_or(0) };
        if opened {
            opened = false;
            if c != b']' && matches!(top, b'[' | b'?') {
                items += 1;
            }
        }
        let after_colon = std::mem::take(&mut colon);
        match c {
            b'"' => {
                let start = i + 1;
                i += 1;
                while i < json.len() && json[i] != b'"' {
                    i += if json[i] == b'\\' { 2 } else { 1 };
                }
                key = &json[start.min(json.len())..i.min(json.len())];
            }
            b'{' | b'[' => {
                items += (c == b'{') as u64;
                opened = c == b'[';
                let kind = if c == b'[' && after_colon && top == b'{' && PACKED_ARRAYS.contains(&key) {
                    b'('
                } else {
                    c
                };
                if stack.len() < LEVELS && deep == 0 {
                    stack.push(kind);
                } else {
                    deep += 1;
                }
            }
            b'}' | b']' => {
                if deep > 0 {
                    deep -= 1;
                } else {
                    stack.pop();
                }
            }
            b',' if matches!(top, b'[' | b'?') => items += 1,
            b':' => {
                colon = true;
                if matches!(top, b'{' | b'?') {
                    items += 1;
                }
            }
            _ => {}
        }
        i += 1;
    }
    items
}

/// How many bytes the file may have, from its first (up to) 12 bytes: a
/// GLB what its header says, JSON [`MAX_GLTF_JSON_BYTES`]; anything else
/// (`/dev/zero`, a PNG) is refused before it is read.
fn file_limit(head: &[u8]) -> std::result::Result<(u64, &'static str), String> {
    if head.starts_with(b"glTF") {
        if head.len() < 12 {
            return Err("GLB header is truncated".into());
        }
        let word = |i: usize| u32::from_le_bytes([head[i], head[i + 1], head[i + 2], head[i + 3]]);
        if word(4) != 2 {
            return Err(format!("GLB version {}, expected 2", word(4)));
        }
        if word(8) < 20 {
            return Err(format!(
                "GLB header says the file has {} bytes, too few for a header and a chunk",
                word(8)
            ));
        }
        return Ok((word(8) as u64, "the length in its GLB header"));
    }
    let text = head.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(head);
    match text.iter().find(|b| !b" \t\r\n".contains(b)) {
        Some(b'{') | None => Ok((MAX_GLTF_JSON_BYTES, "the most a .gltf may have")),
        Some(_) => Err("not a glTF file: neither a GLB header nor a JSON object".into()),
    }
}

/// The JSON and the BIN chunk of a GLB (or the whole file as JSON), every
/// length checked against the bytes there are.
fn split_glb(bytes: &[u8]) -> std::result::Result<(&[u8], Option<&[u8]>), String> {
    if !bytes.starts_with(b"glTF") {
        return Ok((bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes), None));
    }
    let word = |b: &[u8]| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
    let total = word(&bytes[8..]);
    if bytes.len() != total {
        return Err(format!("GLB header says the file has {total} bytes, it has {}", bytes.len()));
    }
    let (mut json, mut bin) = (None, None);
    let mut rest = &bytes[12..];
    while !rest.is_empty() {
        if rest.len() < 8 {
            return Err("GLB chunk header is truncated".into());
        }
        let len = word(rest);
        let data = 8usize
            .checked_add(len)
            .and_then(|end| rest.get(8..end))
            .ok_or_else(|| format!("GLB chunk of {len} bytes runs past the end of the file"))?;
        match (json.is_some(), &rest[4..8]) {
            (false, b"JSON") => json = Some(data),
            (false, _) => return Err("GLB's first chunk is not JSON".into()),
            (true, b"BIN\0") if bin.is_none() => bin = Some(data),
            // The spec has readers ignore chunks of unknown types.
            _ => {}
        }
        rest = &rest[8 + len..];
    }
    Ok((json.ok_or("GLB has no JSON chunk")?, bin))
}

/// Checks every cross-reference and enum the loader follows, so that the
/// gltf crate's accessors (which index and unwrap) cannot panic on a
/// malformed file. (Its own validation is stricter than a geometry load
/// needs: it refuses infinite POSITION bounds and harmless extensions.)
fn check_references(root: &gltf::json::Root) -> std::result::Result<(), String> {
    use gltf::json::validation::Checked;
    let (nodes, meshes, accessors, views, buffers) = (
        root.nodes.len(),
        root.meshes.len(),
        root.accessors.len(),
        root.buffer_views.len(),
        root.buffers.len(),
    );
    let bad =
        |what: String, i: usize, n: usize| format!("{what} refers to index {i}, but there are only {n}");
    if let Some(s) = root.scene
        && s.value() >= root.scenes.len()
    {
        return Err(bad("the default scene".into(), s.value(), root.scenes.len()));
    }
    for (k, sc) in root.scenes.iter().enumerate() {
        for n in &sc.nodes {
            if n.value() >= nodes {
                return Err(bad(format!("scene {k}"), n.value(), nodes));
            }
        }
    }
    for (k, node) in root.nodes.iter().enumerate() {
        if let Some(m) = node.mesh
            && m.value() >= meshes
        {
            return Err(bad(format!("node {k} mesh"), m.value(), meshes));
        }
        for c in node.children.iter().flatten() {
            if c.value() >= nodes {
                return Err(bad(format!("node {k} child"), c.value(), nodes));
            }
        }
    }
    for (k, mesh) in root.meshes.iter().enumerate() {
        for (j, p) in mesh.primitives.iter().enumerate() {
            let tag = format!("mesh {k} primitive {j}");
            if matches!(p.mode, Checked::Invalid) {
                return Err(format!("{tag}: invalid mode"));
            }
            for a in p.attributes.values().chain(p.indices.iter()) {
                if a.value() >= accessors {
                    return Err(bad(format!("{tag} accessor"), a.value(), accessors));
                }
            }
        }
    }
    for (k, a) in root.accessors.iter().enumerate() {
        if matches!(a.component_type, Checked::Invalid) || matches!(a.type_, Checked::Invalid) {
            return Err(format!("accessor {k}: invalid component type or type"));
        }
        let sparse = a.sparse.iter().flat_map(|s| {
            let ok = !matches!(s.indices.component_type, Checked::Invalid);
            [(s.indices.buffer_view.value(), ok), (s.values.buffer_view.value(), true)]
        });
        for (v, ok) in a.buffer_view.iter().map(|v| (v.value(), true)).chain(sparse) {
            if !ok {
                return Err(format!("accessor {k}: invalid sparse index type"));
            }
            if v >= views {
                return Err(bad(format!("accessor {k} buffer view"), v, views));
            }
        }
    }
    for (k, v) in root.buffer_views.iter().enumerate() {
        if v.buffer.value() >= buffers {
            return Err(bad(format!("buffer view {k}"), v.buffer.value(), buffers));
        }
    }
    Ok(())
}

/// What the scene's node graph asks for, counted before anything is read.
struct Plan {
    /// Per node: triangles in one instance of its subtree; 0 means the walk
    /// skips it.
    tris: Vec<u128>,
    /// Per mesh: the instances (paths from a root) of nodes that hold it.
    mesh_uses: Vec<u128>,
    /// Triangles over every instance.
    triangles: u128,
    /// Skipped faces over every instance (saturating).
    skipped: u128,
    /// What the walk costs: node instances with a triangle below them, and
    /// the child links it scans there.
    walk: u128,
}

/// Triangles and skipped faces of one primitive, from accessor counts.
fn primitive_faces(root: &Root, p: &json::mesh::Primitive) -> (u128, u128) {
    let positions = p.attributes.get(&Checked::Valid(Semantic::Positions));
    let n = match (p.indices, positions) {
        (Some(a), _) | (None, Some(&a)) => root.accessors[a.value()].count.0 as u128,
        (None, None) => 0,
    };
    match p.mode {
        Checked::Valid(Mode::Triangles) => (n / 3, (n % 3 != 0) as u128),
        Checked::Valid(Mode::TriangleStrip | Mode::TriangleFan) if n >= 3 => (n - 2, 0),
        Checked::Valid(Mode::TriangleStrip | Mode::TriangleFan) => (0, (n > 0) as u128),
        _ => (0, 0),
    }
}

/// Counts the scene's triangles, skipped faces and instances over the node
/// graph, memoized per node (a DAG of 40 doubling levels is 2^40 paths but
/// 41 nodes), with an explicit stack; a cycle is an error.
fn plan(root: &Root, roots: &[usize]) -> std::result::Result<Plan, String> {
    let mesh: Vec<(u128, u128)> = root
        .meshes
        .iter()
        .map(|m| {
            m.primitives
                .iter()
                .map(|p| primitive_faces(root, p))
                .fold((0u128, 0u128), |(t, s), (a, b)| (t.saturating_add(a), s.saturating_add(b)))
        })
        .collect();
    let n = root.nodes.len();
    let (mut tris, mut walk) = (vec![0u128; n], vec![0u128; n]);
    // 0: not seen, 1: on the current path, 2: counted.
    let mut state = vec![0u8; n];
    let mut post_order = Vec::new();
    let mut stack: Vec<(usize, usize)> = Vec::new();
    for &r in roots {
        if state[r] == 2 {
            continue;
        }
        state[r] = 1;
        stack.push((r, 0));
        while let Some(top) = stack.last_mut() {
            let (v, next) = *top;
            let children = root.nodes[v].children.as_deref().unwrap_or(&[]);
            if let Some(c) = children.get(next) {
                top.1 += 1;
                let c = c.value();
                match state[c] {
                    0 => {
                        state[c] = 1;
                        stack.push((c, 0));
                    }
                    1 => return Err(format!("node graph has a cycle through node {c}")),
                    _ => {}
                }
                continue;
            }
            stack.pop();
            state[v] = 2;
            post_order.push(v);
            let mt = root.nodes[v].mesh.map_or(0, |m| mesh[m.value()].0);
            let (mut t, mut w) = (mt, 1 + children.len() as u128);
            for c in children.iter().map(|c| c.value()) {
                t = t.saturating_add(tris[c]);
                w = w.saturating_add(walk[c]);
            }
            tris[v] = t;
            walk[v] = if t > 0 { w } else { 0 };
        }
    }
    // Paths to each node, parents before children (reverse post-order).
    let mut paths = vec![0u128; n];
    for &r in roots {
        paths[r] = paths[r].saturating_add(1);
    }
    let mut mesh_uses = vec![0u128; root.meshes.len()];
    for &v in post_order.iter().rev() {
        for c in root.nodes[v].children.iter().flatten() {
            paths[c.value()] = paths[c.value()].saturating_add(paths[v]);
        }
        if let Some(m) = root.nodes[v].mesh {
            mesh_uses[m.value()] = mesh_uses[m.value()].saturating_add(paths[v]);
        }
    }
    let skipped =
        mesh_uses.iter().zip(&mesh).fold(0u128, |a, (&u, &(_, s))| a.saturating_add(u.saturating_mul(s)));
    let sum = |v: &[u128]| roots.iter().fold(0u128, |a, &r| a.saturating_add(v[r]));
    Ok(Plan { triangles: sum(&tris), walk: sum(&walk), skipped, tris, mesh_uses })
}

/// A node's local transform, as the gltf crate computes it.
fn local_matrix(node: &json::Node) -> Mat4 {
    let t = match node.matrix {
        Some(m) => gltf::scene::Transform::Matrix {
            matrix: [
                [m[0], m[1], m[2], m[3]],
                [m[4], m[5], m[6], m[7]],
                [m[8], m[9], m[10], m[11]],
                [m[12], m[13], m[14], m[15]],
            ],
        },
        None => gltf::scene::Transform::Decomposed {
            translation: node.translation.unwrap_or([0.0, 0.0, 0.0]),
            rotation: node.rotation.unwrap_or_default().0,
            scale: node.scale.unwrap_or([1.0, 1.0, 1.0]),
        },
    };
    Mat4::from_cols_array_2d(&t.matrix())
}

/// Every buffer's bytes and `byteLength`: the GLB's BIN chunk (borrowed), a
/// `data:` URI, or a file inside the scene's folder. A file is read once,
/// up to the most any buffer naming it needs, however many buffers name it
/// (by any path, or, on Unix, by a hard link), so the buffers cost what the
/// files hold, not what their count times a file holds.
fn load_buffers<'a>(
    path: &Path,
    root: &Root,
    mut bin: Option<&'a [u8]>,
    out: &mut SceneBuilder,
) -> Result<Vec<(Bytes<'a>, usize)>> {
    let err = |what: String| Error::mesh(path, what);
    let mut folder: Option<PathBuf> = None;
    // Each buffer's bytes, or the file (index into `files`) they come from,
    // and its byteLength.
    let mut sources: Vec<(Source<'a>, usize)> = Vec::with_capacity(root.buffers.len());
    // Files to read: as resolved, and the most bytes a buffer needs of each.
    let mut files: Vec<(PathBuf, usize)> = Vec::new();
    let mut known: HashMap<FileId, usize> = HashMap::new();
    // Each path as resolved, recorded once ([`Scene::files`](super::Scene::files)).
    let mut recorded: HashSet<PathBuf> = HashSet::new();
    for (i, b) in root.buffers.iter().enumerate() {
        let len = usize::try_from(b.byte_length.0)
            .map_err(|_| err(format!("buffer {i}: byteLength {} is too large", b.byte_length.0)))?;
        let data: Cow<'a, [u8]> = match b.uri.as_deref() {
            None => Cow::Borrowed(bin.take().ok_or_else(|| {
                err(format!("buffer {i} has no uri, and there is no (unclaimed) GLB binary chunk"))
            })?),
            // Decoded by the gltf crate without a base folder, so it can
            // touch no file.
            Some(uri) if uri.starts_with("data:") => Cow::Owned(
                gltf::buffer::Data::from_source(gltf::buffer::Source::Uri(uri), None)
                    .map_err(|e| err(format!("buffer {i}: bad data URI: {e}")))?
                    .0,
            ),
            Some(uri) => {
                if folder.is_none() {
                    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
                    folder = Some(dir.canonicalize().map_err(|e| Error::io(dir, e))?);
                }
                let file = match resolve(folder.as_deref().expect("set above"), uri) {
                    Ok(f) => f,
                    Err(Unresolved::Refused(why)) => {
                        return Err(err(format!(
                            "buffer {i} uri {uri:?} is not read: {why} (buffer files are read only from inside the scene's folder)"
                        )));
                    }
                    Err(Unresolved::Missing(e)) => {
                        return Err(err(format!("buffer {i} file {uri:?} not found ({e})")));
                    }
                };
                if recorded.insert(file.clone()) {
                    out.read_file(&file);
                }
                let id = file_id(&file).map_err(|e| Error::io(&file, e))?;
                let k = *known.entry(id).or_insert_with(|| {
                    files.push((file, 0));
                    files.len() - 1
                });
                files[k].1 = files[k].1.max(len);
                sources.push((Source::File(k), len));
                continue;
            }
        };
        if data.len() < len {
            return Err(err(format!("buffer {i} has {} bytes, fewer than its byteLength {len}", data.len())));
        }
        sources.push((Source::Bytes(Rc::new(data)), len));
    }
    let mut read: Vec<Bytes<'a>> = Vec::with_capacity(files.len());
    for (file, len) in &files {
        let f = std::fs::File::open(file).map_err(|e| Error::io(file, e))?;
        let size = f.metadata().map(|m| m.len()).unwrap_or(0);
        let mut v = Vec::with_capacity((*len).min(size as usize));
        f.take(*len as u64).read_to_end(&mut v).map_err(|e| Error::io(file, e))?;
        read.push(Rc::new(Cow::Owned(v)));
    }
    let mut buffers = Vec::with_capacity(sources.len());
    for (i, (source, len)) in sources.into_iter().enumerate() {
        let data = match source {
            Source::Bytes(b) => b,
            Source::File(k) => read[k].clone(),
        };
        if data.len() < len {
            return Err(err(format!("buffer {i} has {} bytes, fewer than its byteLength {len}", data.len())));
        }
        buffers.push((data, len));
    }
    Ok(buffers)
}

/// A buffer's bytes (borrowed from a GLB, or owned), shared by the
/// buffers that name one file.
type Bytes<'a> = Rc<Cow<'a, [u8]>>;

/// Where a buffer's bytes come from: there already, or file `k` of those
/// [`load_buffers`] reads.
enum Source<'a> {
    Bytes(Bytes<'a>),
    File(usize),
}

/// What names a file's bytes: device and inode on Unix (so hard links are
/// one file), the canonical path elsewhere.
#[cfg(unix)]
type FileId = (u64, u64);
#[cfg(not(unix))]
type FileId = PathBuf;

#[cfg(unix)]
fn file_id(file: &Path) -> std::io::Result<FileId> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(file)?;
    Ok((m.dev(), m.ino()))
}

#[cfg(not(unix))]
fn file_id(file: &Path) -> std::io::Result<FileId> {
    Ok(file.to_path_buf())
}

/// Why a buffer uri gives no file to read.
enum Unresolved {
    /// It names something outside the scene's folder, or not a file.
    Refused(String),
    /// It names nothing.
    Missing(std::io::Error),
}

/// The file a relative buffer `uri` names inside `folder` (canonical).
fn resolve(folder: &Path, uri: &str) -> std::result::Result<PathBuf, Unresolved> {
    use Unresolved::Refused;
    // RFC 3986: a colon in the first segment starts a scheme (a Windows
    // drive letter looks the same); only data: URIs are read.
    if uri.split(['/', '\\', '?', '#']).next().is_some_and(|s| s.contains(':')) {
        return Err(Refused("it has a URI scheme, and only data: URIs and relative paths are read".into()));
    }
    let decoded = String::from_utf8(percent_decode(uri))
        .map_err(|_| Refused("it is not UTF-8 once percent-decoded".into()))?
        .replace('\\', "/");
    let rel = Path::new(&decoded);
    if rel.components().any(|c| matches!(c, Component::RootDir | Component::Prefix(_))) {
        return Err(Refused("it is an absolute path".into()));
    }
    // Canonical: `..` and every symlink resolved, so the prefix test below
    // is about where the bytes really are.
    let file = folder.join(rel).canonicalize().map_err(Unresolved::Missing)?;
    if !file.starts_with(folder) {
        return Err(Refused("it resolves to a file outside the scene's folder".into()));
    }
    if !file.is_file() {
        return Err(Refused("it is not a regular file".into()));
    }
    Ok(file)
}

/// One accessor's elements, read on demand: element `i` is the `elem`
/// bytes at `i * stride` of `data` (its view from the accessor's offset),
/// or its sparse substitute. Made only once every range is checked, so any
/// `i` below `count` lies inside the data; a read costs what is read, not
/// what the accessor holds.
struct Elements<'a> {
    data: &'a [u8],
    stride: usize,
    elem: usize,
    count: usize,
    sparse: Option<Substitutes<'a>>,
}

/// A sparse accessor's substitutions: `n` indices of `size` bytes each,
/// checked strictly increasing and below the accessor's count, and their
/// values.
struct Substitutes<'a> {
    indices: &'a [u8],
    size: usize,
    values: &'a [u8],
    n: usize,
}

impl Substitutes<'_> {
    /// Sparse index `j` (below `n`).
    fn index(&self, j: usize) -> usize {
        let b = &self.indices[j * self.size..];
        match self.size {
            1 => b[0] as usize,
            2 => u16::from_le_bytes([b[0], b[1]]) as usize,
            _ => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize,
        }
    }
}

impl<'a> Elements<'a> {
    /// The bytes of element `i` (below `count`): its sparse value, found by
    /// binary search over the increasing indices, or its own.
    fn get(&self, i: usize) -> &'a [u8] {
        if let Some(s) = &self.sparse {
            let (mut lo, mut hi) = (0, s.n);
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                match s.index(mid).cmp(&i) {
                    Ordering::Less => lo = mid + 1,
                    Ordering::Greater => hi = mid,
                    Ordering::Equal => {
                        let values: &'a [u8] = s.values;
                        return &values[mid * self.elem..(mid + 1) * self.elem];
                    }
                }
            }
        }
        let data: &'a [u8] = self.data;
        &data[i * self.stride..i * self.stride + self.elem]
    }
}

/// A float VEC3.
fn vec3(b: &[u8]) -> Vec3 {
    let f = |i: usize| f32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    Vec3::new(f(0), f(4), f(8))
}

/// An unsigned byte, short or int index (by its size).
fn index(b: &[u8]) -> u32 {
    match b.len() {
        1 => b[0] as u32,
        2 => u16::from_le_bytes([b[0], b[1]]) as u32,
        _ => u32::from_le_bytes([b[0], b[1], b[2], b[3]]),
    }
}

/// Buffer view `v`'s bytes and stride, checked: inside its buffer, and a
/// stride the spec allows (a multiple of 4 from 4 to 252) that holds an
/// `elem`-byte element.
fn view<'a>(
    root: &Root,
    buffers: &[&'a [u8]],
    v: usize,
    elem: usize,
) -> std::result::Result<(&'a [u8], Option<usize>), String> {
    let view = &root.buffer_views[v];
    let b = view.buffer.value();
    let data = buffers[b];
    let offset = view.byte_offset.map_or(0, |o| o.0);
    let end = offset
        .checked_add(view.byte_length.0)
        .filter(|&e| e <= data.len() as u64)
        .ok_or_else(|| format!("reads buffer view {v}, which runs past buffer {b}"))?;
    let stride = view.byte_stride.map(|s| s.0);
    if let Some(s) = stride
        && (!(4..=252).contains(&s) || s % 4 != 0 || s < elem)
    {
        return Err(format!(
            "reads buffer view {v}, whose byteStride {s} is not a multiple of 4 from 4 to 252 of at least the element size {elem}"
        ));
    }
    Ok((&data[offset as usize..end as usize], stride))
}

/// Accessors of the load, read through [`Elements`]. Making one checks its
/// fields (a few comparisons), and a sparse accessor's indices (once for
/// every run of index bytes, however many accessors share it).
struct Accessors<'a> {
    root: &'a Root,
    buffers: &'a [&'a [u8]],
    /// Sparse index runs (view, byte offset, index size, count) checked
    /// strictly increasing, with their last (largest) index.
    checked: HashMap<(usize, u64, usize, usize), usize>,
    /// Sparse index bytes that may still be checked: the buffers' bytes,
    /// which honest files' index runs (each its own bytes) cannot pass, so
    /// accessors sharing index data at different offsets cannot make the
    /// checks cost more than the file holds.
    budget: u64,
}

impl<'a> Accessors<'a> {
    fn new(root: &'a Root, buffers: &'a [&'a [u8]]) -> Self {
        let budget = buffers.iter().map(|b| b.len() as u64).sum();
        Accessors { root, buffers, checked: HashMap::new(), budget }
    }

    /// Accessor `k` as float VEC3 positions, in mesh space.
    fn positions(&mut self, k: usize) -> std::result::Result<Elements<'a>, String> {
        let a = &self.root.accessors[k];
        if !matches!(a.component_type, Checked::Valid(GenericComponentType(ComponentType::F32)))
            || !matches!(a.type_, Checked::Valid(Type::Vec3))
            || a.normalized
        {
            return Err("POSITION is not float VEC3 (quantized positions are not supported)".into());
        }
        self.elements(k, 12).map_err(|m| format!("POSITION accessor {k} {m}"))
    }

    /// Accessor `k` as unsigned integer indices (read with [`index`]).
    fn indices(&mut self, k: usize) -> std::result::Result<Elements<'a>, String> {
        let a = &self.root.accessors[k];
        let size = match a.component_type {
            Checked::Valid(GenericComponentType(ComponentType::U8)) => 1,
            Checked::Valid(GenericComponentType(ComponentType::U16)) => 2,
            Checked::Valid(GenericComponentType(ComponentType::U32)) => 4,
            _ => 0,
        };
        if size == 0 || !matches!(a.type_, Checked::Valid(Type::Scalar)) {
            return Err("indices are not unsigned integer scalars".into());
        }
        self.elements(k, size).map_err(|m| format!("index accessor {k} {m}"))
    }

    /// Accessor `k`'s `count` elements of `elem` bytes each, sparse
    /// substitutions included. Every field is checked here, so no offset,
    /// stride or count can index out of the data.
    fn elements(&mut self, k: usize, elem: usize) -> std::result::Result<Elements<'a>, String> {
        let (root, buffers) = (self.root, self.buffers);
        let a = &root.accessors[k];
        let count = usize::try_from(a.count.0).map_err(|_| format!("count {} is too large", a.count.0))?;
        let Some(v) = a.buffer_view else {
            return Err("has no bufferView (all zeros, by the spec; not supported)".into());
        };
        let (data, stride) = view(root, buffers, v.value(), elem)?;
        let stride = stride.unwrap_or(elem);
        let offset = a.byte_offset.map_or(0, |o| o.0);
        if count > 0 {
            let need = (count as u64 - 1)
                .checked_mul(stride as u64)
                .and_then(|x| x.checked_add(offset))
                .and_then(|x| x.checked_add(elem as u64));
            if need.is_none_or(|n| n > data.len() as u64) {
                return Err(format!("runs past its buffer view {}", v.value()));
            }
        }
        let data = &data[offset.min(data.len() as u64) as usize..];
        let sparse = match &a.sparse {
            Some(s) => Some(self.substitutes(s, count, elem).map_err(|m| format!("sparse: {m}"))?),
            None => None,
        };
        Ok(Elements { data, stride, elem, count, sparse })
    }

    /// A sparse accessor's substitutions, checked: 1 to `count` indices,
    /// strictly increasing and below `count`, and values, from views without
    /// a stride.
    fn substitutes(
        &mut self,
        s: &json::accessor::sparse::Sparse,
        count: usize,
        elem: usize,
    ) -> std::result::Result<Substitutes<'a>, String> {
        let (root, buffers) = (self.root, self.buffers);
        let n = usize::try_from(s.count.0).unwrap_or(usize::MAX);
        if n == 0 || n > count {
            return Err(format!("count {} must be from 1 to the accessor's count {count}", s.count.0));
        }
        let size = match s.indices.component_type {
            Checked::Valid(IndexComponentType(ComponentType::U8)) => 1,
            Checked::Valid(IndexComponentType(ComponentType::U16)) => 2,
            Checked::Valid(IndexComponentType(ComponentType::U32)) => 4,
            _ => return Err("indices are not unsigned byte, short or int".into()),
        };
        let iv = s.indices.buffer_view.value();
        let (idata, istride) = view(root, buffers, iv, size)?;
        let (vdata, vstride) = view(root, buffers, s.values.buffer_view.value(), elem)?;
        if istride.is_some() || vstride.is_some() {
            return Err("its buffer views must not have a byteStride".into());
        }
        let fits = |off: u64, size: usize, data: &[u8]| {
            (n as u64)
                .checked_mul(size as u64)
                .and_then(|x| x.checked_add(off))
                .is_some_and(|e| e <= data.len() as u64)
        };
        let (ioff, voff) = (s.indices.byte_offset.0, s.values.byte_offset.0);
        if !fits(ioff, size, idata) {
            return Err("indices run past their buffer view".into());
        }
        if !fits(voff, elem, vdata) {
            return Err("values run past their buffer view".into());
        }
        let sub = Substitutes { indices: &idata[ioff as usize..], size, values: &vdata[voff as usize..], n };
        let past = |j: usize| format!("index {j} is {}, past the accessor's count {count}", sub.index(j));
        let key = (iv, ioff, size, n);
        let last = match self.checked.get(&key) {
            Some(&last) => last,
            None => {
                let bytes = (n * size) as u64;
                if bytes > self.budget {
                    return Err(format!(
                        "its {n} indices (byte {ioff} of view {iv}) and the other sparse indices checked come to more than the buffers' {} bytes: sparse accessors share index data",
                        buffers.iter().map(|b| b.len() as u64).sum::<u64>()
                    ));
                }
                self.budget -= bytes;
                let mut prev: Option<usize> = None;
                for j in 0..n {
                    let i = sub.index(j);
                    if i >= count {
                        return Err(past(j));
                    }
                    if let Some(p) = prev
                        && i <= p
                    {
                        return Err(format!("index {j} is {i}, not above the one before it ({p})"));
                    }
                    prev = Some(i);
                }
                self.checked.insert(key, prev.expect("n >= 1"));
                prev.expect("n >= 1")
            }
        };
        if last >= count {
            // Increasing: the first index past the count is found by bisection.
            let (mut lo, mut hi) = (0, n);
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if sub.index(mid) < count { lo = mid + 1 } else { hi = mid }
            }
            return Err(past(lo));
        }
        Ok(sub)
    }
}

/// Pushes one instance of a triangle primitive, placed by `world`; points
/// and lines push nothing.
fn primitive(
    acc: &mut Accessors<'_>,
    prim: &json::mesh::Primitive,
    world: Mat4,
    out: &mut SceneBuilder,
) -> std::result::Result<(), Fault> {
    let Checked::Valid(mode) = prim.mode else {
        return Err(Fault::What("invalid mode".into()));
    };
    if !matches!(mode, Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan) {
        return Ok(());
    }
    let Some(pa) = prim.attributes.get(&Checked::Valid(Semantic::Positions)).map(|a| a.value()) else {
        return Err(Fault::What("has no POSITION attribute".into()));
    };
    let positions = acc.positions(pa)?;
    let indices = match prim.indices {
        Some(ia) => Some(acc.indices(ia.value())?),
        None => None,
    };
    emit(mode, &positions, indices.as_ref(), world, out)
}

/// Pushes the triangles of `indices` (or of the vertices in order) into
/// `positions`, placed by `world`. Each index is read and checked as it is
/// used; those no triangle uses (an incomplete last triangle, a strip or fan
/// of under 3) are checked too. (Their skipped faces are counted by the
/// plan, over every instance at once.)
fn emit(
    mode: Mode,
    positions: &Elements<'_>,
    indices: Option<&Elements<'_>>,
    world: Mat4,
    out: &mut SceneBuilder,
) -> std::result::Result<(), Fault> {
    let n = indices.map_or(positions.count, |x| x.count);
    let vertex = |k: usize| -> std::result::Result<usize, Fault> {
        let Some(ix) = indices else { return Ok(k) };
        let i = index(ix.get(k));
        if i as usize >= positions.count {
            return Err(Fault::What(format!("index {k} is {i}, out of range (0..{})", positions.count)));
        }
        Ok(i as usize)
    };
    let triangles = match mode {
        Mode::Triangles => n / 3,
        _ => n.saturating_sub(2),
    };
    // Transform every vertex once, unless there are more vertices than the
    // triangles use: an instance then costs what its triangles cost.
    let placed: Vec<Vec3>;
    let p: &dyn Fn(usize) -> Vec3 = if positions.count <= 3 * triangles {
        placed = (0..positions.count).map(|i| world.transform_point3(vec3(positions.get(i)))).collect();
        &|i| placed[i]
    } else {
        &|i| world.transform_point3(vec3(positions.get(i)))
    };
    let mut push = |a: usize, b: usize, c: usize| out.push(p(a), p(b), p(c)).map(drop).map_err(Fault::Scene);
    match mode {
        Mode::Triangles => {
            for t in 0..n / 3 {
                push(vertex(3 * t)?, vertex(3 * t + 1)?, vertex(3 * t + 2)?)?;
            }
        }
        Mode::TriangleStrip => {
            for k in 2..n {
                let (a, b, c) = (vertex(k - 2)?, vertex(k - 1)?, vertex(k)?);
                // Every other strip triangle flips to keep one winding.
                if k % 2 == 0 {
                    push(a, b, c)?;
                } else {
                    push(b, a, c)?;
                }
            }
        }
        Mode::TriangleFan => {
            for k in 2..n {
                push(vertex(0)?, vertex(k - 1)?, vertex(k)?)?;
            }
        }
        _ => {}
    }
    let used = match mode {
        Mode::Triangles => n / 3 * 3,
        _ if n >= 3 => n,
        _ => 0,
    };
    for k in used..n {
        vertex(k)?;
    }
    Ok(())
}

/// Decodes `%XX` escapes of a relative URI (glTF URIs are RFC 3986).
fn percent_decode(uri: &str) -> Vec<u8> {
    let b = uri.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        if b[i] == b'%'
            && i + 2 < b.len()
            && let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2]))
        {
            out.push((h * 16 + l) as u8);
            i += 3;
            continue;
        }
        out.push(b[i]);
        i += 1;
    }
    out
}
