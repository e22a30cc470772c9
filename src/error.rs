//! The one error type of the crate. Every variant says what went wrong and where.

use std::path::PathBuf;

/// Result alias used throughout mlbvh.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in mlbvh. None of these is a panic: user
/// input (files, options, budgets) always comes back as one of these.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file extension names no format mlbvh reads.
    #[error("{path}: unknown scene format (expected .obj, .gltf, .glb or .ply, optionally .gz)")]
    UnknownFormat { path: PathBuf },
    /// The file is in a known format but its content is broken.
    #[error("{path}: {what}")]
    Mesh { path: PathBuf, what: String },
    /// The scene has no triangle left after dropping bad ones.
    #[error(
        "{name}: the scene has no valid triangles ({input} input triangles: {non_finite} with non-finite vertices, {degenerate} of zero area)"
    )]
    EmptyScene { name: String, input: u64, non_finite: u64, degenerate: u64 },
    /// A scene load past the cap it was given
    /// ([`LoadOptions::max_triangles`](crate::scene::LoadOptions::max_triangles),
    /// below what 32-bit ids name; past those it is [`Error::TooManyTriangles`]).
    #[error("{path}: {what} ({cap})")]
    TriangleCap {
        path: PathBuf,
        /// What the scene holds, against `max`.
        what: String,
        /// The cap in triangles.
        max: u64,
        /// How the cap was set, as the caller names it ("the load's
        /// max_triangles"; a command line names its flag instead).
        cap: String,
    },
    /// The scene has more triangles than 32-bit triangle ids can name.
    #[error("the scene has more than {max} input triangles (triangle ids are 32-bit)")]
    TooManyTriangles { max: u64 },
    /// No GPU adapter, and the caller (or `MLBVH_REQUIRE_GPU=1`) demanded one.
    #[error(
        "no GPU adapter found ({0}); install lavapipe (`apt-get install mesa-vulkan-drivers`) or use the CPU backend"
    )]
    NoAdapter(String),
    /// The adapter exists but the device could not be created.
    #[error("could not create a GPU device: {0}")]
    Device(String),
    /// A GPU operation failed (validation, out of memory, lost device, mapping).
    #[error("GPU error in {stage}: {what}")]
    Gpu { stage: &'static str, what: String },
    /// An allocation would take mlbvh past its GPU memory budget.
    #[error("GPU budget exceeded in {stage}: {requested} more bytes with {in_use} in use, budget {budget}")]
    Budget { stage: &'static str, requested: u64, in_use: u64, budget: u64 },
    /// A `.mlbvh` file's header, table or top-level tree is not sound.
    #[error("{path}: {what}")]
    Format { path: PathBuf, what: String },
    /// One block of a `.mlbvh` file is not sound (checksum or structure).
    #[error("{path}: block {block}: {what}")]
    CorruptBlock { path: PathBuf, block: u32, what: String },
    /// An output path that mlbvh will not write: it names a folder, a
    /// special file or a symbolic link, or one of the inputs.
    #[error("{path}: {what}")]
    Output { path: PathBuf, what: String },
    /// Data that could not be encoded into an output file in its format
    /// (an image or EXR encoder's error, which may be a failed write).
    #[error("{path}: {what}")]
    Encode { path: PathBuf, what: String },
    /// An option is out of range.
    #[error("invalid option {name}: {what}")]
    InvalidOption { name: &'static str, what: String },
    // The tracer's.
    /// A ray file that cannot be read as rays: not a whole number of
    /// 32-byte rays, or a path that is no file or pipe.
    #[error("{path}: {what}")]
    RayFile { path: PathBuf, what: String },
    /// A `.mlbvh` file that is sound but that the GPU tracer cannot walk: a
    /// block deeper than its traversal stack (the CPU tracer can).
    #[error("block {block} is {depth} levels deep; the GPU traversal walks at most {max}")]
    BlockTooDeep { block: u32, depth: u32, max: u32 },

    // The builder's.
    /// A block too large for this adapter: its SBVH's largest buffer (one
    /// decision record per possible reference) must fit one storage binding.
    #[error(
        "a block of {triangles} triangles needs {bytes} bytes in one binding, over this adapter's {max_binding} (at most {max_triangles} triangles)"
    )]
    BlockTooLarge { triangles: u64, bytes: u64, max_binding: u64, max_triangles: u64 },

    /// An invariant of mlbvh's own failed: a bug, or a GPU that computed
    /// wrongly. Never the input's fault.
    #[error("internal error in {stage}: {what}")]
    Internal { stage: &'static str, what: String },
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub(crate) fn mesh(path: impl Into<PathBuf>, what: impl Into<String>) -> Self {
        Error::Mesh { path: path.into(), what: what.into() }
    }
    /// A load of `path` past its cap of `max` triangles: `what` it holds.
    pub(crate) fn triangle_cap(path: impl Into<PathBuf>, what: impl Into<String>, max: u64) -> Self {
        Error::TriangleCap {
            path: path.into(),
            what: what.into(),
            max,
            cap: "the load's max_triangles".into(),
        }
    }
}
