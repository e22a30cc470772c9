//! Triangle input: the scene every later stage reads, in chunks.
//!
//! A [`Scene`] holds the kept triangles in chunks of at most
//! [`CHUNK_TRIANGLES`], so no stage ever needs one allocation the size of the
//! scene. Loaders for OBJ ([`obj`]), glTF 2.0 ([`gltf`]) and PLY ([`ply`]),
//! each optionally gzip-compressed, feed a [`SceneBuilder`].
//!
//! **Triangle ids.** Every input triangle gets the next id in input order,
//! whether it is kept or not, so ids stay stable when bad triangles are
//! dropped: OBJ and PLY faces in file order, an n-gon as the fan
//! (0,k,k+1); glTF as described in [`gltf`]. Blocks, trees and hits all
//! speak in these ids.
//!
//! **Dropped triangles.** A triangle with a non-finite vertex coordinate, or
//! whose edge cross product is exactly zero (zero area), is counted in
//! [`DropStats`] and never passed on. A face of fewer than three vertices
//! makes no triangle and gets no id; it is counted as
//! [`DropStats::skipped_faces`].
//!
//! **Hostile input.** A loader returns an error, never panics, and holds
//! memory in proportion to what the file really contains:
//! - a line (OBJ, ascii PLY, the PLY header) may have at most
//!   [`MAX_LINE_BYTES`]; a longer one is an error naming its line;
//! - gzip output may pass [`GZIP_RATIO_FLOOR`] bytes only while it stays
//!   within [`LoadOptions::max_gzip_ratio`] times the compressed bytes
//!   read (deflate can reach ~1032x; real meshes compress 2-10x);
//! - at most [`LoadOptions::max_triangles`] input triangles; glTF counts
//!   the triangles its node graph would make (instancing included) before
//!   reading any geometry and refuses the file up front;
//! - a glTF's JSON may have at most [`gltf::MAX_GLTF_JSON_BYTES`] and
//!   [`LoadOptions::max_gltf_json_items`] objects, members and array
//!   elements, counted before it is parsed;
//! - glTF reads buffer files only inside the scene file's folder (see
//!   [`gltf`]).

pub mod gltf;
pub mod obj;
pub mod ply;
mod reader;
mod stream;
pub mod synthetic;

pub use stream::StreamedScene;

use crate::error::{Error, Result};
use glam::Vec3;
use std::path::{Path, PathBuf};

/// Why a loader's inner part stopped: the file (a message, which the
/// loader prefixes with the path and where), or the scene being built.
pub(crate) enum Fault {
    What(String),
    Scene(Error),
}

impl From<String> for Fault {
    fn from(s: String) -> Self {
        Fault::What(s)
    }
}

impl From<&str> for Fault {
    fn from(s: &str) -> Self {
        Fault::What(s.into())
    }
}

/// Triangles per chunk of a [`Scene`]: 1 Mi triangles, 36 MiB of vertices.
pub const CHUNK_TRIANGLES: usize = 1 << 20;

/// Triangles of a chunk a [`StreamedScene`] hands on: smaller than a loaded
/// scene's, so that its chunks in flight (three, 40 bytes a triangle) take
/// 7.5 MiB of a RAM budget, not 120.
pub const STREAM_CHUNK_TRIANGLES: usize = 1 << 16;

/// Longest line the text loaders accept: 1 MiB (a face line of 100k
/// vertices fits). Bounds what one line can take however the file ends.
pub const MAX_LINE_BYTES: usize = 1 << 20;

/// Gzip output up to this many bytes (64 MiB) is never refused by the
/// ratio rule ([`LoadOptions::max_gzip_ratio`]).
pub const GZIP_RATIO_FLOOR: u64 = 64 << 20;

/// The default [`LoadOptions::max_gzip_ratio`]: 100, ten times what real
/// meshes reach, a tenth of what a deflate bomb reaches.
pub const GZIP_MAX_RATIO: u64 = 100;

/// The default [`LoadOptions::max_gltf_json_items`]: 6 Mi (6,291,456)
/// objects, members and array elements in a glTF's JSON, so that the parsed
/// document stays within about 1 GiB: the worst cases measured at this cap
/// are 3 Mi empty nodes (`{}`, 224 bytes each parsed: 907 MiB of heap) and
/// one accessor `min` object of 6 Mi members (950 MB resident, its 68 MB of
/// text included). A scene of a million nodes, each with a mesh, a name and
/// a matrix, counts 5 M.
pub const GLTF_MAX_JSON_ITEMS: u64 = 6 << 20;

/// The most input triangles 32-bit triangle ids can name: 2^32 - 1 (ids
/// 0 to 2^32 - 2; `u32::MAX` is a hit's miss marker).
pub const MAX_TRIANGLE_IDS: u64 = u32::MAX as u64;

/// Limits for [`Scene::load_with`].
///
/// ```no_run
/// use mlbvh::scene::LoadOptions;
/// // A service reading untrusted files: no more than RAM holds.
/// let options = LoadOptions { max_triangles: 100_000_000, ..Default::default() };
/// let scene = mlbvh::Scene::load_with("upload.glb", &options)?;
/// # Ok::<(), mlbvh::Error>(())
/// ```
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoadOptions {
    /// The most input triangles (kept and dropped) a scene may have;
    /// default (and at most) [`MAX_TRIANGLE_IDS`]. A scene holds 40 bytes
    /// a kept triangle, and glTF instancing lets a small file ask for
    /// many, so set this to what memory allows when files are untrusted.
    pub max_triangles: u64,
    /// Gzip output past [`GZIP_RATIO_FLOOR`] may be at most this many times
    /// the compressed bytes read so far; default [`GZIP_MAX_RATIO`].
    pub max_gzip_ratio: u64,
    /// The most objects, object members and array elements (outside
    /// strings) a glTF's JSON may have, counted before it is parsed;
    /// default [`GLTF_MAX_JSON_ITEMS`]. The numbers of node `children`,
    /// `matrix`, `translation`, `rotation`, `scale`, mesh `weights` and
    /// skin `joints` arrays are not counted (they parse into 4 bytes or
    /// less each).
    pub max_gltf_json_items: u64,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            max_triangles: MAX_TRIANGLE_IDS,
            max_gzip_ratio: GZIP_MAX_RATIO,
            max_gltf_json_items: GLTF_MAX_JSON_ITEMS,
        }
    }
}

/// One triangle as three vertices, the layout shared with WGSL
/// (`array<f32>`, 9 floats per triangle).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Triangle {
    pub v: [[f32; 3]; 3],
}
const _: () = assert!(std::mem::size_of::<Triangle>() == 36);

impl Triangle {
    pub fn new(a: Vec3, b: Vec3, c: Vec3) -> Self {
        Triangle { v: [a.to_array(), b.to_array(), c.to_array()] }
    }
    pub fn vertex(&self, i: usize) -> Vec3 {
        Vec3::from_array(self.v[i])
    }
    /// Why a triangle is dropped, if it is.
    pub fn defect(&self) -> Option<Defect> {
        if !self.v.iter().flatten().all(|c| c.is_finite()) {
            return Some(Defect::NonFinite);
        }
        // In f64: an f32 cross product underflows to zero for triangles
        // smaller than ~1e-19 that are not degenerate at all.
        let (a, b, c) = (self.vertex(0).as_dvec3(), self.vertex(1).as_dvec3(), self.vertex(2).as_dvec3());
        if (b - a).cross(c - a) == glam::DVec3::ZERO {
            return Some(Defect::Degenerate);
        }
        None
    }
}

/// Why a triangle was dropped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Defect {
    /// A vertex coordinate is NaN or infinite.
    NonFinite,
    /// The triangle has zero area.
    Degenerate,
}

/// Counts of dropped triangles, and of faces that made no triangle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize))]
pub struct DropStats {
    /// Triangles with a NaN or infinite vertex coordinate.
    pub non_finite: u64,
    /// Triangles of zero area.
    pub degenerate: u64,
    /// Faces of fewer than three vertices (OBJ `f 1 2`, a PLY list of 0 to
    /// 2 indices, a glTF triangle list's incomplete last triangle, a strip
    /// or fan of under 3 vertices). They made no triangle and have no id,
    /// so they are not in [`total`](Self::total).
    pub skipped_faces: u64,
}

impl DropStats {
    /// Dropped triangles (they have ids): `non_finite + degenerate`.
    pub fn total(&self) -> u64 {
        self.non_finite + self.degenerate
    }
}

/// A borrowed chunk of kept triangles with their ids (ascending).
#[derive(Clone, Copy, Debug)]
pub struct Chunk<'a> {
    pub triangles: &'a [Triangle],
    pub ids: &'a [u32],
}

/// Anything the build stages can read triangles from, chunk by chunk, as
/// many times as they need. Ids must be strictly ascending across chunks.
pub trait TriangleSource {
    /// Number of kept triangles.
    fn len(&self) -> u64;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Input triangles, kept and dropped: one past the largest id.
    fn input_triangles(&self) -> u64 {
        self.len()
    }
    /// Calls `f` for each chunk in id order. Chunks hold at most
    /// [`CHUNK_TRIANGLES`] triangles.
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()>;
    /// Bytes a pass allocates for itself while it runs (a streamed file's
    /// vertex arrays and chunks in flight): what a RAM budget must leave
    /// it. 0 for a source that holds its triangles already.
    fn pass_bytes(&self) -> u64 {
        0
    }
}

/// A scene in host memory, in chunks.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    chunks: Vec<(Vec<Triangle>, Vec<u32>)>,
    len: u64,
    input_triangles: u64,
    dropped: DropStats,
    /// Every file the load read: the scene file, then a glTF's buffers.
    files: Vec<PathBuf>,
    /// Most bytes the loader held beside the chunks (the vertex arrays
    /// that faces index).
    held: u64,
}

impl Scene {
    /// Loads a scene file, choosing the loader by extension (`.obj`,
    /// `.gltf`, `.glb`, `.ply`, each optionally with `.gz`).
    ///
    /// ```no_run
    /// let scene = mlbvh::Scene::load("dragon.ply.gz")?;
    /// println!("{} triangles, {} dropped", scene.len_kept(), scene.dropped().total());
    /// # Ok::<(), mlbvh::Error>(())
    /// ```
    pub fn load(path: impl AsRef<Path>) -> Result<Scene> {
        Self::load_with(path, &LoadOptions::default())
    }

    /// [`Scene::load`] within `options`' limits. A `max_triangles` above
    /// [`MAX_TRIANGLE_IDS`] is an error.
    pub fn load_with(path: impl AsRef<Path>, options: &LoadOptions) -> Result<Scene> {
        let path = path.as_ref();
        Self::check_options(options)?;
        Self::read(path, options, Sink::Keep)
    }

    /// The checks [`Scene::load_with`] makes of `options`.
    fn check_options(options: &LoadOptions) -> Result<()> {
        if options.max_triangles > MAX_TRIANGLE_IDS {
            return Err(Error::InvalidOption {
                name: "max_triangles",
                what: format!(
                    "{} is more than 32-bit triangle ids can name ({MAX_TRIANGLE_IDS})",
                    options.max_triangles
                ),
            });
        }
        if options.max_gzip_ratio == 0 {
            return Err(Error::InvalidOption { name: "max_gzip_ratio", what: "must be at least 1".into() });
        }
        Ok(())
    }

    /// Runs the loader of `path`'s format into a builder with `sink`.
    fn read(path: &Path, options: &LoadOptions, sink: Sink) -> Result<Scene> {
        let name = path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default();
        let base = name.strip_suffix(".gz").unwrap_or(&name);
        let ext = base.rsplit_once('.').map(|(_, e)| e).unwrap_or("");
        let mut builder = SceneBuilder::named(path.display().to_string());
        builder.max_triangles = options.max_triangles;
        if !matches!(sink, Sink::Keep) {
            builder.chunk = STREAM_CHUNK_TRIANGLES;
        }
        builder.sink = sink;
        builder.read_file(path);
        match ext {
            "obj" => obj::load(path, options, &mut builder)?,
            "ply" => ply::load(path, options, &mut builder)?,
            "gltf" | "glb" => gltf::load(path, options, &mut builder)?,
            _ => {
                return Err(Error::UnknownFormat { path: path.to_path_buf() });
            }
        }
        builder.finish()
    }

    /// Number of kept triangles.
    pub fn len_kept(&self) -> u64 {
        self.len
    }
    /// Number of input triangles, kept and dropped (= one past the last id).
    pub fn input_triangles(&self) -> u64 {
        self.input_triangles
    }
    /// Every file the load read, the scene file first, then (glTF) each
    /// buffer file as resolved inside the scene's folder, once however many
    /// buffers name it: what an output must not replace. Empty for a scene
    /// built in memory.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
    pub fn dropped(&self) -> DropStats {
        self.dropped
    }
    /// The kept triangle with this index among kept triangles.
    pub fn triangle(&self, kept_index: u64) -> Option<(u32, Triangle)> {
        let (c, i) =
            ((kept_index / CHUNK_TRIANGLES as u64) as usize, (kept_index % CHUNK_TRIANGLES as u64) as usize);
        let (t, ids) = self.chunks.get(c)?;
        Some((*ids.get(i)?, t[i]))
    }
}

impl TriangleSource for Scene {
    fn len(&self) -> u64 {
        self.len
    }
    fn input_triangles(&self) -> u64 {
        self.input_triangles
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        for (t, ids) in &self.chunks {
            f(Chunk { triangles: t, ids })?;
        }
        Ok(())
    }
}

/// Builds a [`Scene`] triangle by triangle, assigning ids and dropping bad
/// triangles.
///
/// ```
/// use glam::Vec3;
/// let mut b = mlbvh::SceneBuilder::new();
/// b.push(Vec3::ZERO, Vec3::X, Vec3::Y)?;       // id 0, kept
/// b.push(Vec3::ZERO, Vec3::X, Vec3::X * 2.0)?; // id 1, zero area: dropped
/// let scene = b.finish()?;
/// assert_eq!(scene.len_kept(), 1);
/// assert_eq!(scene.dropped().degenerate, 1);
/// # Ok::<(), mlbvh::Error>(())
/// ```
#[derive(Debug)]
pub struct SceneBuilder {
    scene: Scene,
    name: Option<String>,
    /// Input triangles allowed ([`LoadOptions::max_triangles`]).
    max_triangles: u64,
    /// Where full chunks go: kept in `scene`, or (a [`StreamedScene`]'s
    /// passes) dropped after counting or sent to the pass's reader.
    sink: Sink,
    /// Triangles of a full chunk: [`CHUNK_TRIANGLES`], or a stream's
    /// smaller [`STREAM_CHUNK_TRIANGLES`].
    chunk: usize,
}

/// What a [`SceneBuilder`] does with a full chunk.
#[derive(Debug)]
enum Sink {
    Keep,
    Count,
    Send(std::sync::mpsc::SyncSender<(Vec<Triangle>, Vec<u32>)>),
}

impl Default for SceneBuilder {
    fn default() -> Self {
        SceneBuilder {
            scene: Scene::default(),
            name: None,
            max_triangles: MAX_TRIANGLE_IDS,
            sink: Sink::Keep,
            chunk: CHUNK_TRIANGLES,
        }
    }
}

impl SceneBuilder {
    pub fn new() -> Self {
        Self::default()
    }
    pub(crate) fn named(name: String) -> Self {
        SceneBuilder { name: Some(name), ..Default::default() }
    }
    /// Input triangles this builder accepts in all.
    pub(crate) fn max_triangles(&self) -> u64 {
        self.max_triangles
    }
    /// Records a file the load reads ([`Scene::files`]).
    pub(crate) fn read_file(&mut self, path: &Path) {
        self.scene.files.push(path.to_path_buf());
    }
    /// Counts a face of fewer than three vertices (no triangle, no id).
    pub(crate) fn skip_face(&mut self) {
        self.skip_faces(1);
    }
    /// Counts `n` such faces at once (glTF: over every instance), saturating.
    pub(crate) fn skip_faces(&mut self, n: u64) {
        let s = &mut self.scene.dropped.skipped_faces;
        *s = s.saturating_add(n);
    }
    /// Adds the next input triangle; returns its id.
    pub fn push(&mut self, a: Vec3, b: Vec3, c: Vec3) -> Result<u32> {
        self.push_triangle(Triangle::new(a, b, c))
    }
    /// Adds the next input triangle; returns its id.
    pub fn push_triangle(&mut self, t: Triangle) -> Result<u32> {
        let s = &mut self.scene;
        if s.input_triangles >= self.max_triangles {
            if self.max_triangles == MAX_TRIANGLE_IDS {
                return Err(Error::TooManyTriangles { max: MAX_TRIANGLE_IDS });
            }
            return Err(Error::triangle_cap(
                self.name.as_deref().unwrap_or("scene"),
                format!("more than {} input triangles", self.max_triangles),
                self.max_triangles,
            ));
        }
        let id = s.input_triangles as u32;
        s.input_triangles += 1;
        match t.defect() {
            Some(Defect::NonFinite) => s.dropped.non_finite += 1,
            Some(Defect::Degenerate) => s.dropped.degenerate += 1,
            None => {
                if s.chunks.last().is_none_or(|c| c.0.len() == self.chunk) {
                    s.chunks.push((Vec::with_capacity(1024), Vec::with_capacity(1024)));
                }
                let c = s.chunks.last_mut().expect("pushed above");
                c.0.push(t);
                c.1.push(id);
                s.len += 1;
                if c.0.len() == self.chunk {
                    self.pass_on()?;
                }
            }
        }
        Ok(id)
    }
    /// Hands the last chunk to the sink, unless it keeps chunks.
    fn pass_on(&mut self) -> Result<()> {
        match &self.sink {
            Sink::Keep => Ok(()),
            Sink::Count => {
                self.scene.chunks.clear();
                Ok(())
            }
            Sink::Send(tx) => match self.scene.chunks.pop() {
                // The reader has stopped (its own error is the pass's).
                Some(c) => tx.send(c).map_err(|_| Error::Internal {
                    stage: "load",
                    what: "the streamed pass's reader stopped".into(),
                }),
                None => Ok(()),
            },
        }
    }
    /// Number of input triangles pushed so far.
    pub fn input_triangles(&self) -> u64 {
        self.scene.input_triangles
    }
    /// The loader holds `bytes` beside the chunks now (its vertex arrays):
    /// the most is kept ([`TriangleSource::pass_bytes`] of a stream).
    pub(crate) fn hold(&mut self, bytes: u64) {
        self.scene.held = self.scene.held.max(bytes);
    }
    /// Finishes the scene. An empty scene (no kept triangle) is an error.
    pub fn finish(mut self) -> Result<Scene> {
        if !self.scene.chunks.is_empty() {
            self.pass_on()?;
        }
        if self.scene.len == 0 {
            return Err(Error::EmptyScene {
                name: self.name.unwrap_or_else(|| "scene".into()),
                input: self.scene.input_triangles,
                non_finite: self.scene.dropped.non_finite,
                degenerate: self.scene.dropped.degenerate,
            });
        }
        Ok(self.scene)
    }
    /// Finishes the scene, allowing it to be empty.
    pub fn finish_allow_empty(self) -> Scene {
        self.scene
    }
}
