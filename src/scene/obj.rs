//! Wavefront OBJ, streamed: positions and faces only.
//!
//! `v x y z` adds a vertex (what follows z, a `w` or a colour, is
//! ignored). `f` lists vertex references `v`, `v/vt`, `v//vn` or
//! `v/vt/vn`: 1-based, or negative to count back from the last vertex so
//! far; a reference to a vertex not yet defined is an error. Only the
//! positions are used (`vt`/`vn` must be integers but are not resolved).
//! Faces become triangles in file order, an n-gon as the fan (0,k,k+1); a
//! face of fewer than three vertices makes none and is counted in
//! [`DropStats::skipped_faces`](super::DropStats). Every other statement
//! (`vt`, `vn`, `o`, `g`, `s`, `usemtl`, `mtllib`, `l`, `p`, free-form
//! geometry, anything unknown) is ignored, so a missing `.mtl` never stops
//! a load; `\` line continuations are not supported.
//!
//! Errors name the line. A line may have at most
//! [`MAX_LINE_BYTES`](super::MAX_LINE_BYTES). Memory: 12 bytes a vertex
//! and one face; triangles stream into the [`SceneBuilder`].

use super::reader;
use super::{LoadOptions, SceneBuilder};
use crate::error::{Error, Result};
use glam::Vec3;
use std::path::Path;

/// Loads an OBJ file (gzip or not) into `out`.
pub fn load(path: &Path, options: &LoadOptions, out: &mut SceneBuilder) -> Result<()> {
    let mut r = reader::open(path, options.max_gzip_ratio)?;
    let mut line = Vec::new();
    let mut verts: Vec<Vec3> = Vec::new();
    let mut face: Vec<usize> = Vec::new();
    let mut line_no = 0u64;
    loop {
        line_no += 1;
        let at = |what: String| Error::mesh(path, format!("line {line_no}: {what}"));
        match reader::read_line(&mut *r, &mut line) {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) => return Err(at(e.to_string())),
        }
        let mut words = line.split(|b| b.is_ascii_whitespace()).filter(|w| !w.is_empty());
        match words.next() {
            Some(b"v") => {
                let mut p = [0f32; 3];
                for c in &mut p {
                    let w = words.next().ok_or_else(|| at("a vertex needs x, y and z".into()))?;
                    *c = std::str::from_utf8(w).ok().and_then(|s| s.parse().ok()).ok_or_else(|| {
                        at(format!("bad vertex coordinate {:?}", String::from_utf8_lossy(w)))
                    })?;
                }
                verts.push(Vec3::from_array(p));
            }
            Some(b"f") => {
                face.clear();
                for w in words {
                    face.push(vertex_ref(w, verts.len()).map_err(at)?);
                }
                if face.len() < 3 {
                    out.skip_face();
                }
                for k in 1..face.len().saturating_sub(1) {
                    out.push(verts[face[0]], verts[face[k]], verts[face[k + 1]])?;
                }
            }
            _ => {}
        }
    }
    out.hold((verts.capacity() * size_of::<Vec3>()) as u64);
    Ok(())
}

/// Resolves one face vertex reference (`v`, `v/vt`, `v//vn`, `v/vt/vn`)
/// against the `n` vertices defined so far, to a 0-based index below `n`.
fn vertex_ref(word: &[u8], n: usize) -> std::result::Result<usize, String> {
    let shown = || String::from_utf8_lossy(word).into_owned();
    let text = std::str::from_utf8(word).map_err(|_| format!("bad vertex reference {:?}", shown()))?;
    let mut parts = text.split('/');
    let v = parts.next().unwrap_or("");
    let (vt, vn) = (parts.next(), parts.next());
    if parts.next().is_some() {
        return Err(format!("bad vertex reference {text:?} (more than v/vt/vn)"));
    }
    // vt and vn are not used, but a malformed one means a malformed file.
    for (name, p) in [("texture", vt), ("normal", vn)] {
        if let Some(p) = p
            && !p.is_empty()
            && p.parse::<i64>().is_err()
        {
            return Err(format!("bad {name} index in vertex reference {text:?}"));
        }
    }
    let i: i64 = v.parse().map_err(|_| format!("bad vertex index in {text:?}"))?;
    let resolved = match i {
        0 => return Err(format!("vertex index 0 in {text:?} (OBJ indices start at 1)")),
        i if i > 0 => i - 1,
        // Relative: -1 is the last vertex so far.
        i => (n as i64).saturating_add(i),
    };
    if resolved < 0 || resolved as u64 >= n as u64 {
        return Err(format!("vertex {i} in {text:?} is not defined ({n} vertices so far)"));
    }
    Ok(resolved as usize)
}
