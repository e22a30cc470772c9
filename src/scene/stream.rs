//! A scene file read again, chunk by chunk, on every pass
//! ([`StreamedScene`]): nothing holds its triangles, so a scene larger
//! than RAM reaches the build stages (which read their source a few
//! times) through a few chunks of memory.

use super::{Chunk, DropStats, LoadOptions, Scene, Sink, Triangle, TriangleSource};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// A scene file as a [`TriangleSource`] that parses the file on every
/// pass instead of holding it: the same triangles, ids and drops as
/// [`Scene::load_with`], with at most three chunks
/// ([`super::STREAM_CHUNK_TRIANGLES`] triangles each, 40 bytes a triangle) in
/// memory at once, the parse running on its own thread a chunk ahead of
/// the reader. What the loaders themselves keep is kept on each pass: the
/// vertex arrays that faces index (OBJ and PLY: 12 bytes a vertex, about
/// 6 a triangle on a scan, against 40 a triangle loaded; a binary PLY of
/// 6M triangles with unshared vertices peaked at 261 MB of RSS streamed
/// against 450 MB loaded), and a glTF's buffers, whole.
///
/// [`StreamedScene::open`] makes one pass to count; each
/// [`TriangleSource::for_each_chunk`] makes another, and fails if the file
/// no longer gives the same counts.
///
/// ```
/// use mlbvh::TriangleSource;
/// let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/good/bunny.obj");
/// let streamed = mlbvh::scene::StreamedScene::open(path, &Default::default())?;
/// let loaded = mlbvh::Scene::load(path)?;
/// assert_eq!(streamed.len(), loaded.len_kept());
/// let mut n = 0;
/// streamed.for_each_chunk(&mut |c| {
///     n += c.triangles.len();
///     Ok(())
/// })?;
/// assert_eq!(n as u64, loaded.len_kept());
/// # Ok::<(), mlbvh::Error>(())
/// ```
#[derive(Clone, Debug)]
pub struct StreamedScene {
    path: PathBuf,
    options: LoadOptions,
    len: u64,
    input_triangles: u64,
    dropped: DropStats,
    files: Vec<PathBuf>,
    /// The loader's own arrays on a pass, as counted at open.
    held: u64,
}

impl StreamedScene {
    /// Opens `path` (any format [`Scene::load`] reads) within `options`'
    /// limits and counts its triangles in one pass. An empty scene is an
    /// error, as for [`Scene::load_with`].
    pub fn open(path: impl AsRef<Path>, options: &LoadOptions) -> Result<StreamedScene> {
        let path = path.as_ref();
        Scene::check_options(options)?;
        let counted = Scene::read(path, options, Sink::Count)?;
        Ok(StreamedScene {
            path: path.to_path_buf(),
            options: *options,
            len: counted.len,
            input_triangles: counted.input_triangles,
            dropped: counted.dropped,
            files: counted.files,
            held: counted.held,
        })
    }
    /// Number of kept triangles.
    pub fn len_kept(&self) -> u64 {
        self.len
    }
    pub fn dropped(&self) -> DropStats {
        self.dropped
    }
    /// Every file a pass reads ([`Scene::files`]).
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl TriangleSource for StreamedScene {
    fn len(&self) -> u64 {
        self.len
    }
    fn input_triangles(&self) -> u64 {
        self.input_triangles
    }
    /// The loader's vertex arrays or a glTF's file and buffers (as the
    /// count at open found them) and three chunks in flight. A glTF's
    /// parsed JSON is not counted (its items are capped:
    /// `LoadOptions::max_gltf_json_items`).
    fn pass_bytes(&self) -> u64 {
        self.held
            + 3 * super::STREAM_CHUNK_TRIANGLES as u64 * (size_of::<Triangle>() + size_of::<u32>()) as u64
    }
    fn for_each_chunk(&self, f: &mut dyn FnMut(Chunk<'_>) -> Result<()>) -> Result<()> {
        // One chunk in the channel, one being parsed, one being read.
        let (tx, rx) = std::sync::mpsc::sync_channel::<(Vec<Triangle>, Vec<u32>)>(1);
        std::thread::scope(|scope| {
            let parse = scope.spawn(|| Scene::read(&self.path, &self.options, Sink::Send(tx)));
            let mut read = Ok(());
            while let Ok((triangles, ids)) = rx.recv() {
                if let Err(e) = f(Chunk { triangles: &triangles, ids: &ids }) {
                    read = Err(e);
                    break;
                }
            }
            // A parse blocked on a full channel sees the reader gone.
            drop(rx);
            let parsed = parse.join().map_err(|_| Error::Internal {
                stage: "load",
                what: format!("{}: the parsing thread panicked", self.path.display()),
            })?;
            read?;
            let scene = parsed?;
            if (scene.len, scene.input_triangles) != (self.len, self.input_triangles) {
                return Err(Error::Mesh {
                    path: self.path.clone(),
                    what: format!(
                        "changed while streamed: {} kept of {} input triangles, {} of {} when opened",
                        scene.len, scene.input_triangles, self.len, self.input_triangles
                    ),
                });
            }
            Ok(())
        })
    }
}
