//! PLY (ascii, binary little and big endian), read as a stream.
//!
//! Only the `vertex` element's `x y z` and the `face` element's index list
//! (`vertex_indices` or `vertex_index`) are used; every other element and
//! property is skipped. Vertices are held in memory (12 bytes each); faces
//! stream straight into the [`SceneBuilder`]. An n-gon becomes the fan
//! (0,k,k+1); a face of fewer than three indices makes no triangle and is
//! counted in [`DropStats::skipped_faces`](super::DropStats). A face index
//! past the vertex count is an error.
//!
//! **Strictness.** An ascii body is read one element a line (blank lines
//! are skipped): a line with more or fewer values than the element's
//! properties take, or a value that is not a number of its property's type
//! (`1.5` or `300` for a `uchar`), is an error naming the line. List
//! counts and face indices must have integer types. A body that ends
//! before the header's element counts are met is a "truncated" error
//! naming the element. Header and ascii lines may have at most
//! [`MAX_LINE_BYTES`](super::MAX_LINE_BYTES). Element counts are not
//! trusted for allocation: storage grows only as elements are read.

use super::reader;
use super::{Fault, LoadOptions, SceneBuilder};
use crate::error::{Error, Result};
use glam::Vec3;
use std::io::BufRead;
use std::path::Path;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Scalar::I8 => "char",
            Scalar::U8 => "uchar",
            Scalar::I16 => "short",
            Scalar::U16 => "ushort",
            Scalar::I32 => "int",
            Scalar::U32 => "uint",
            Scalar::F32 => "float",
            Scalar::F64 => "double",
        }
    }
    /// The range of an integer type; `None` for a float type.
    fn int_range(self) -> Option<(i64, i64)> {
        Some(match self {
            Scalar::I8 => (i8::MIN as i64, i8::MAX as i64),
            Scalar::U8 => (0, u8::MAX as i64),
            Scalar::I16 => (i16::MIN as i64, i16::MAX as i64),
            Scalar::U16 => (0, u16::MAX as i64),
            Scalar::I32 => (i32::MIN as i64, i32::MAX as i64),
            Scalar::U32 => (0, u32::MAX as i64),
            Scalar::F32 | Scalar::F64 => return None,
        })
    }
}

#[derive(Clone, Debug)]
struct Property {
    name: String,
    /// `Some(count type)` for a list property.
    list: Option<Scalar>,
    ty: Scalar,
}

#[derive(Clone, Debug)]
struct Element {
    name: String,
    count: u64,
    props: Vec<Property>,
}

/// Why reading a value stopped.
enum Fail {
    /// The input ended.
    Truncated,
    /// A malformed value or line (or a read error), said in words.
    Bad(String),
}

/// Value reader over the body, in one of the three encodings.
struct Body<'a> {
    r: &'a mut dyn BufRead,
    format: Format,
    /// Ascii: the current element's line and its tokens' spans.
    line: Vec<u8>,
    toks: Vec<(usize, usize)>,
    pos: usize,
    line_no: u64,
}

impl Body<'_> {
    /// Starts the next element: in ascii, reads its line.
    fn begin(&mut self) -> std::result::Result<(), Fail> {
        if self.format != Format::Ascii {
            return Ok(());
        }
        loop {
            self.line_no += 1;
            match reader::read_line(self.r, &mut self.line) {
                Ok(true) => {}
                Ok(false) => return Err(Fail::Truncated),
                Err(e) => return Err(Fail::Bad(e.to_string())),
            }
            self.toks.clear();
            self.pos = 0;
            let mut start = None;
            for (i, b) in self.line.iter().enumerate() {
                match (b.is_ascii_whitespace(), start) {
                    (false, None) => start = Some(i),
                    (true, Some(a)) => {
                        self.toks.push((a, i));
                        start = None;
                    }
                    _ => {}
                }
            }
            if let Some(a) = start {
                self.toks.push((a, self.line.len()));
            }
            if !self.toks.is_empty() {
                return Ok(());
            }
        }
    }

    /// Ends an element: in ascii, its line must hold nothing more.
    fn end(&self) -> std::result::Result<(), Fail> {
        if self.format == Format::Ascii && self.pos < self.toks.len() {
            return Err(Fail::Bad(format!(
                "{} values, more than the element's properties take ({})",
                self.toks.len(),
                self.pos
            )));
        }
        Ok(())
    }

    fn token(&mut self) -> std::result::Result<&str, Fail> {
        let Some(&(a, b)) = self.toks.get(self.pos) else {
            return Err(Fail::Bad(format!(
                "{} values, fewer than the element's properties take",
                self.toks.len()
            )));
        };
        self.pos += 1;
        std::str::from_utf8(&self.line[a..b]).map_err(|_| Fail::Bad("a value is not ascii".into()))
    }

    fn read(&mut self, ty: Scalar) -> std::result::Result<f64, Fail> {
        match self.format {
            Format::Ascii => {
                let tok = self.token()?;
                let bad = || Fail::Bad(format!("bad {} value {tok:?}", ty.name()));
                match ty.int_range() {
                    Some((lo, hi)) => {
                        let v: i64 = tok.parse().map_err(|_| bad())?;
                        if v < lo || v > hi {
                            return Err(Fail::Bad(format!("{v} is out of range for {}", ty.name())));
                        }
                        Ok(v as f64)
                    }
                    None => tok.parse::<f64>().map_err(|_| bad()),
                }
            }
            Format::BinaryLe | Format::BinaryBe => {
                let mut b = [0u8; 8];
                let n = ty.size();
                self.r.read_exact(&mut b[..n]).map_err(|e| match e.kind() {
                    std::io::ErrorKind::UnexpectedEof => Fail::Truncated,
                    _ => Fail::Bad(e.to_string()),
                })?;
                if self.format == Format::BinaryBe {
                    b[..n].reverse();
                }
                Ok(match ty {
                    Scalar::I8 => b[0] as i8 as f64,
                    Scalar::U8 => b[0] as f64,
                    Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Scalar::F64 => f64::from_le_bytes(b),
                })
            }
        }
    }

    /// Reads a float property keeping f32 values bit-exact (an f32 widened to
    /// f64 and back is unchanged, ascii parses straight to the nearest f32).
    fn read_f32(&mut self, ty: Scalar) -> std::result::Result<f32, Fail> {
        if self.format == Format::Ascii && ty.int_range().is_none() {
            let tok = self.token()?;
            return tok.parse::<f32>().map_err(|_| Fail::Bad(format!("bad {} value {tok:?}", ty.name())));
        }
        Ok(self.read(ty)? as f32)
    }

    fn skip(&mut self, p: &Property) -> std::result::Result<(), Fail> {
        match p.list {
            None => {
                self.read(p.ty)?;
            }
            Some(ct) => {
                let n = self.read(ct)?;
                for _ in 0..list_len(n)? {
                    self.read(p.ty)?;
                }
            }
        }
        Ok(())
    }

    /// Reads element `i` of `e` with `f`, between [`begin`](Self::begin)
    /// and [`end`](Self::end); errors say where.
    fn element<T>(
        &mut self,
        e: &Element,
        i: u64,
        f: impl FnOnce(&mut Self) -> std::result::Result<T, Fail>,
    ) -> std::result::Result<T, String> {
        let r = self.begin().and_then(|()| f(self)).and_then(|v| self.end().map(|()| v));
        // The element's name comes from the file: escaped, so that it
        // cannot break the one-line error or drive a terminal.
        let name = e.name.escape_debug();
        r.map_err(|fail| match fail {
            Fail::Truncated => {
                format!("truncated: the file ends in {name} {i} (the header says {})", e.count)
            }
            Fail::Bad(m) if self.format == Format::Ascii => {
                format!("line {} ({name} {i}): {m}", self.line_no)
            }
            Fail::Bad(m) => format!("{name} {i}: {m}"),
        })
    }
}

fn list_len(n: f64) -> std::result::Result<u64, Fail> {
    if n < 0.0 || n.fract() != 0.0 || n > 1e6 {
        return Err(Fail::Bad(format!("bad list length {n}")));
    }
    Ok(n as u64)
}

/// Reads the header; returns the format, the elements and the number of
/// lines read.
fn parse_header(r: &mut dyn BufRead) -> std::result::Result<(Format, Vec<Element>, u64), String> {
    let mut line = Vec::new();
    let mut line_no = 0u64;
    let mut read_line = |line: &mut Vec<u8>| -> std::result::Result<u64, String> {
        line_no += 1;
        match reader::read_line(r, line) {
            Ok(true) => Ok(line_no),
            Ok(false) => Err("header ends before end_header".into()),
            Err(e) => Err(format!("line {line_no}: {e}")),
        }
    };
    read_line(&mut line)?;
    if line.trim_ascii_end() != b"ply" {
        return Err("not a PLY file (missing 'ply' magic)".into());
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let n = loop {
        let n = read_line(&mut line)?;
        let text = String::from_utf8_lossy(&line);
        let w: Vec<&str> = text.split_ascii_whitespace().collect();
        let ty = |t: &str| Scalar::parse(t).ok_or(format!("line {n}: unknown type {t:?}"));
        match w.as_slice() {
            ["end_header"] => break n,
            ["format", f, _version] => {
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::BinaryLe,
                    "binary_big_endian" => Format::BinaryBe,
                    _ => return Err(format!("line {n}: unknown PLY format {f:?}")),
                })
            }
            ["comment", ..] | ["obj_info", ..] | [] => {}
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count.parse().map_err(|_| format!("line {n}: bad element count {count:?}"))?,
                props: Vec::new(),
            }),
            ["property", "list", ct, t, name] => {
                let e = elements.last_mut().ok_or(format!("line {n}: property before any element"))?;
                let ct = ty(ct)?;
                if ct.int_range().is_none() {
                    return Err(format!("line {n}: list count type {} is not an integer type", ct.name()));
                }
                e.props.push(Property { name: name.to_string(), list: Some(ct), ty: ty(t)? });
            }
            ["property", t, name] => {
                let e = elements.last_mut().ok_or(format!("line {n}: property before any element"))?;
                e.props.push(Property { name: name.to_string(), list: None, ty: ty(t)? });
            }
            _ => return Err(format!("line {n}: bad header line {:?}", text.trim_end())),
        }
    };
    Ok((format.ok_or("header has no format line")?, elements, n))
}

/// Loads a PLY file (gzip or not) into `out`.
pub fn load(path: &Path, options: &LoadOptions, out: &mut SceneBuilder) -> Result<()> {
    let mut r = reader::open(path, options.max_gzip_ratio)?;
    load_from(&mut *r, out).map_err(|e| match e {
        Fault::What(what) => Error::mesh(path, what),
        Fault::Scene(e) => e,
    })
}

/// Reads PLY from a stream.
pub(crate) fn load_from(r: &mut dyn BufRead, out: &mut SceneBuilder) -> std::result::Result<(), Fault> {
    let (format, elements, header_lines) = parse_header(r)?;
    let mut body = Body { r, format, line: Vec::new(), toks: Vec::new(), pos: 0, line_no: header_lines };
    let mut vertices: Option<Vec<Vec3>> = None;
    let mut saw_face = false;
    for e in &elements {
        // An element without properties takes no bytes (and, in ascii, no
        // line that is not blank), however many the header says.
        if e.props.is_empty() && e.name != "vertex" && e.name != "face" {
            continue;
        }
        match e.name.as_str() {
            "vertex" => {
                let idx = |n: &str| e.props.iter().position(|p| p.name == n && p.list.is_none());
                let (x, y, z) = match (idx("x"), idx("y"), idx("z")) {
                    (Some(x), Some(y), Some(z)) => (x, y, z),
                    _ => return Err("vertex element lacks x, y or z".into()),
                };
                // Grown as read: the count is the file's claim, not a fact.
                let mut v = Vec::with_capacity(e.count.min(1 << 16) as usize);
                for vi in 0..e.count {
                    let p = body.element(e, vi, |body| {
                        let mut p = [0f32; 3];
                        for (k, prop) in e.props.iter().enumerate() {
                            match [x, y, z].iter().position(|&a| a == k) {
                                Some(s) => p[s] = body.read_f32(prop.ty)?,
                                None => body.skip(prop)?,
                            }
                        }
                        Ok(p)
                    })?;
                    v.push(Vec3::from_array(p));
                }
                out.hold((v.capacity() * size_of::<Vec3>()) as u64);
                vertices = Some(v);
            }
            "face" => {
                let verts = vertices.as_ref().ok_or("face element comes before the vertex element")?;
                let list = e
                    .props
                    .iter()
                    .position(|p| {
                        p.list.is_some() && (p.name == "vertex_indices" || p.name == "vertex_index")
                    })
                    .ok_or("face element has no vertex_indices list")?;
                let index_type = e.props[list].ty;
                if index_type.int_range().is_none() {
                    return Err(Fault::What(format!(
                        "face property {} has type {}; vertex indices must be integers",
                        e.props[list].name,
                        index_type.name()
                    )));
                }
                saw_face = true;
                let mut poly: Vec<usize> = Vec::with_capacity(16);
                for fi in 0..e.count {
                    body.element(e, fi, |body| {
                        for (k, prop) in e.props.iter().enumerate() {
                            if k != list {
                                body.skip(prop)?;
                                continue;
                            }
                            let n = list_len(body.read(prop.list.expect("list property"))?)?;
                            poly.clear();
                            for _ in 0..n {
                                let i = body.read(prop.ty)?;
                                if i < 0.0 || i >= verts.len() as f64 {
                                    return Err(Fail::Bad(format!(
                                        "vertex index {i} out of range (0..{})",
                                        verts.len()
                                    )));
                                }
                                poly.push(i as usize);
                            }
                        }
                        Ok(())
                    })?;
                    if poly.len() < 3 {
                        out.skip_face();
                    }
                    for k in 1..poly.len().saturating_sub(1) {
                        out.push(verts[poly[0]], verts[poly[k]], verts[poly[k + 1]]).map_err(Fault::Scene)?;
                    }
                }
            }
            _ => {
                for i in 0..e.count {
                    body.element(e, i, |body| {
                        for p in &e.props {
                            body.skip(p)?;
                        }
                        Ok(())
                    })?;
                }
            }
        }
    }
    if !saw_face {
        return Err("no face element".into());
    }
    Ok(())
}
