//! Streaming, atomic `.mlbvh` writer, and [`AtomicFile`], the atomic
//! replacement every output of mlbvh goes through.

use super::{ALIGN, BlockEntry, Header, MAGIC, VERSION, checksum};
use crate::bvh::{Aabb, BlockTriangle, Node};
use crate::error::{Error, Result};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// A file written under a temporary name beside its target,
/// `.NAME.mlbvh-tmp-PID-N` (hidden; readable only by its owner, mode 0600,
/// while it is written), and renamed over the target by
/// [`AtomicFile::commit`]: the target is the old file or the whole new
/// one, never a part. The new file gets the old one's permissions, or,
/// for a new name, what a plain create would give (0666 less the umask).
/// Dropped uncommitted (an error, a panic), the temporary is removed.
///
/// The target may be a new name or an existing regular file; a folder, a
/// special file (FIFO, device, socket) or a symbolic link is refused, on
/// create and again on commit, so that a rename never replaces one. The
/// temporary is locked ([`File::try_lock`]) while it is written: creating
/// an `AtomicFile` removes the stale temporaries of the same target that
/// a killed process left behind ([`remove_stale_temporaries`] says which;
/// [`AtomicFile::removed_stale`] lists them). [`remove_temporaries`]
/// removes this process's live temporaries (for a signal handler).
///
/// ```
/// use std::io::Write;
/// let path = std::env::temp_dir().join(format!("doc-atomic-{}.bin", std::process::id()));
/// let mut f = mlbvh::format::AtomicFile::create(&path)?;
/// f.write_all(b"all or nothing").map_err(|e| mlbvh::Error::Io { path: path.clone(), source: e })?;
/// f.commit()?;
/// assert_eq!(std::fs::read(&path).unwrap(), b"all or nothing");
/// // A folder is never replaced.
/// assert!(mlbvh::format::AtomicFile::create(std::env::temp_dir()).is_err());
/// # std::fs::remove_file(path).ok();
/// # Ok::<(), mlbvh::Error>(())
/// ```
pub struct AtomicFile {
    path: PathBuf,
    tmp: PathBuf,
    file: Option<File>,
    committed: bool,
    /// Stale temporaries of the same target removed by the create.
    removed: Vec<PathBuf>,
}

/// The temporaries of live [`AtomicFile`]s in this process.
struct Live {
    /// Set by [`remove_temporaries`]: the process is exiting, no file may
    /// be created or committed after it.
    closing: bool,
    tmps: Vec<PathBuf>,
}

static LIVE: Mutex<Live> = Mutex::new(Live { closing: false, tmps: Vec::new() });
static SEQ: AtomicU64 = AtomicU64::new(0);

fn live() -> std::sync::MutexGuard<'static, Live> {
    // A panic elsewhere while holding it leaves the list itself sound.
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

/// Removes the temporary file of every live [`AtomicFile`] (and so every
/// [`Writer`]) of this process and makes any later create or commit fail,
/// so nothing is put in place after it; returns how many were removed.
/// For a handler of SIGTERM, SIGINT or SIGHUP that then exits: it takes a
/// lock, so call it from an ordinary thread (such as signal-hook's
/// iterator), not from the signal handler itself.
pub fn remove_temporaries() -> usize {
    let mut l = live();
    l.closing = true;
    let tmps = std::mem::take(&mut l.tmps);
    tmps.iter().filter(|t| std::fs::remove_file(t).is_ok()).count()
}

fn interrupted(path: &Path) -> Error {
    Error::io(path, std::io::Error::new(std::io::ErrorKind::Interrupted, "the process is exiting (signal)"))
}

/// Refuses a target that a rename must not replace, or that names no file.
fn check_target(path: &Path) -> Result<()> {
    let bad = |what: &str| Err(Error::Output { path: path.to_path_buf(), what: what.into() });
    let bytes = path.as_os_str().as_encoded_bytes();
    let last = bytes.rsplit(|&b| b == b'/' || (cfg!(windows) && b == b'\\')).next().unwrap_or_default();
    if last.is_empty() || last == b"." || last == b".." {
        return bad("names a folder, not a file");
    }
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_file() => Ok(()),
        Ok(m) => {
            let kind = super::file_kind(&m);
            if m.file_type().is_symlink() {
                bad(&format!("is {kind}; mlbvh replaces only regular files (name the file it points to)"))
            } else if m.is_dir() {
                bad(&format!(
                    "is an existing {}; an output must be a new or a regular file",
                    kind.trim_start_matches("a ")
                ))
            } else {
                bad(&format!("is a special file ({kind}); an output must be a new or a regular file"))
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(Error::io(path, e)),
    }
}

/// Checks, writing nothing, that `path` may be written as an output by
/// [`AtomicFile`] (or [`Writer`]): its folder exists, and it is a new name
/// or a regular file. For a caller that wants to refuse before long work;
/// the checks are made again on create and commit.
pub fn check_output(path: &Path) -> Result<()> {
    check_target(path)?;
    let dir = super::folder_of(path);
    // I/O errors (as the create would give), saying which folder.
    let (kind, what) = match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => return Ok(()),
        Ok(_) => (std::io::ErrorKind::NotADirectory, format!("{} is not a folder", dir.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            (e.kind(), format!("its folder {} does not exist", dir.display()))
        }
        Err(e) => return Err(Error::io(path, e)),
    };
    Err(Error::io(path, std::io::Error::new(kind, what)))
}

/// Whether two metadata are of the same file (Unix: device and inode).
fn same_inode(a: &std::fs::Metadata, b: &std::fs::Metadata) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        a.dev() == b.dev() && a.ino() == b.ino()
    }
    #[cfg(not(unix))]
    {
        let _ = (a, b);
        true
    }
}

/// Whether `a` and `b` name the same file however spelt (`./x`, a
/// symbolic link, a hard link): the same file where both exist (Unix:
/// device and inode), else the same canonical path (of the folder, for a
/// name not yet made). For refusing an output that is an input.
pub fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
        return same_inode(&x, &y);
    }
    let resolve = |p: &Path| -> Option<PathBuf> {
        p.canonicalize().ok().or_else(|| Some(super::folder_of(p).canonicalize().ok()?.join(p.file_name()?)))
    };
    matches!((resolve(a), resolve(b)), (Some(x), Some(y)) if x == y)
}

/// The name of this version's temporaries of `target`:
/// `.TARGET.mlbvh-tmp-PID-N`.
fn temp_name(target: &std::ffi::OsStr, n: u64) -> std::ffi::OsString {
    let mut t = std::ffi::OsString::from(".");
    t.push(target);
    t.push(format!(".mlbvh-tmp-{}-{n}", std::process::id()));
    t
}

/// The two forms of a temporary's name.
#[derive(Clone, Copy, Debug, PartialEq)]
enum TempForm {
    /// `.TARGET.mlbvh-tmp-PID-N`: this version's, made by nobody else.
    Current,
    /// `TARGET.tmp-PID[-N]`: an older mlbvh's, a name a user may also
    /// give a file, so removed only when its bytes are a .mlbvh's.
    Legacy,
}

/// Which temporary of `target` `name` is, if any.
fn temp_form(name: &[u8], target: &[u8]) -> Option<TempForm> {
    let digits = |p: &[u8]| !p.is_empty() && p.iter().all(u8::is_ascii_digit);
    if let Some(rest) = name
        .strip_prefix(b".")
        .and_then(|r| r.strip_prefix(target))
        .and_then(|r| r.strip_prefix(b".mlbvh-tmp-"))
    {
        let mut parts = rest.splitn(2, |&b| b == b'-');
        return (parts.next().is_some_and(digits) && parts.next().is_some_and(digits))
            .then_some(TempForm::Current);
    }
    let rest = name.strip_prefix(target)?.strip_prefix(b".tmp-")?;
    let mut parts = rest.splitn(2, |&b| b == b'-');
    parts.all(digits).then_some(TempForm::Legacy)
}

/// Whether `path` has the name of a temporary of `target` in the same
/// folder (this version's `.NAME.mlbvh-tmp-PID-N`, or an older one's
/// `NAME.tmp-PID[-N]`): one that creating an [`AtomicFile`] of `target`
/// may remove when no live writer holds it. A caller can refuse such a
/// path as an input.
pub fn is_temporary_of(path: &Path, target: &Path) -> bool {
    let (Some(n), Some(t)) = (path.file_name(), target.file_name()) else { return false };
    let dir = |p: &Path| super::folder_of(p).canonicalize().ok();
    temp_form(n.as_encoded_bytes(), t.as_encoded_bytes()).is_some()
        && dir(path).is_some_and(|d| Some(d) == dir(target))
}

/// Whether an older mlbvh's temporary holds what only mlbvh writes there:
/// nothing yet, the magic (a whole file not yet renamed), or the zeroed
/// header room every mlbvh writer reserves first (4 KiB or more). A hit
/// file or picture of an older version is left: a user's file is not
/// told from it.
fn looks_like_mlbvh(f: &mut File, len: u64) -> bool {
    use std::io::Read;
    if len == 0 {
        return true;
    }
    let mut head = vec![0u8; ALIGN as usize];
    let mut n = 0;
    while n < head.len() {
        match f.read(&mut head[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(_) => return false,
        }
    }
    head[..n].starts_with(&MAGIC) || (n == head.len() && head.iter().all(|&b| b == 0))
}

#[cfg(unix)]
fn owned_by_me(m: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    unsafe extern "C" {
        // uid_t is 32-bit on every Unix Rust supports.
        fn geteuid() -> u32;
    }
    // SAFETY: geteuid takes nothing, always succeeds and touches no memory.
    m.uid() == unsafe { geteuid() }
}

#[cfg(not(unix))]
fn owned_by_me(_: &std::fs::Metadata) -> bool {
    true
}

/// Removes temporaries of `target` in `dir` that no live writer holds
/// locked: leftovers of a killed process (see [`TempForm`] for which).
/// Lock, not process ids, decides: ids are reused. Best effort: what
/// cannot be checked is left. Returns what was removed.
fn remove_stale(dir: &Path, target: &std::ffi::OsStr, mine: Option<&Path>) -> Vec<PathBuf> {
    let mut removed = Vec::new();
    let Ok(entries) = std::fs::read_dir(dir) else { return removed };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(form) = temp_form(name.as_encoded_bytes(), target.as_encoded_bytes()) else { continue };
        let p = dir.join(&name);
        if mine.is_some_and(|m| m.file_name() == Some(&name)) {
            continue;
        }
        let Ok(before) = std::fs::symlink_metadata(&p) else { continue };
        if !before.is_file() || (form == TempForm::Legacy && !owned_by_me(&before)) {
            continue;
        }
        let Ok(mut f) = File::open(&p) else { continue };
        if f.try_lock().is_err() {
            continue;
        }
        if form == TempForm::Legacy && !looks_like_mlbvh(&mut f, before.len()) {
            continue;
        }
        // Still the file that was locked (not replaced since the look)?
        if f.metadata().is_ok_and(|m| same_inode(&m, &before))
            && std::fs::symlink_metadata(&p).is_ok_and(|m| same_inode(&m, &before))
            && std::fs::remove_file(&p).is_ok()
        {
            removed.push(p);
        }
    }
    removed
}

/// Removes the stale temporaries of `target` (in its folder) that a
/// killed mlbvh left: this version's `.NAME.mlbvh-tmp-PID-N` that no live
/// writer holds locked, and an older version's `NAME.tmp-PID[-N]` only
/// when it is also this user's and holds what mlbvh writes first (it is
/// empty, or starts with [`MAGIC`](super::MAGIC) or with the 4 KiB of
/// zeros a writer reserves for the header). Returns the paths removed;
/// best effort, what cannot be checked is left. [`AtomicFile::create`]
/// does this too; a caller that wants to name what is removed calls it
/// first.
pub fn remove_stale_temporaries(target: impl AsRef<Path>) -> Vec<PathBuf> {
    let target = target.as_ref();
    let Some(name) = target.file_name() else { return Vec::new() };
    remove_stale(super::folder_of(target), name, None)
}

/// The permissions a committed file gets: the old file's (read, write and
/// execute bits; set-id bits go, as a rewrite in place would lose them),
/// or, for a new name, those a plain create in `dir` gives (0666 less the
/// umask, or as a default ACL says), learnt from an empty probe file of
/// a temporary's name, so no process-wide umask is changed to read it.
#[cfg(unix)]
fn permissions_for(path: &Path, dir: &Path, name: &std::ffi::OsStr) -> Option<std::fs::Permissions> {
    use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.is_file() => return Some(std::fs::Permissions::from_mode(m.permissions().mode() & 0o777)),
        Ok(_) => return None,
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => return None,
        Err(_) => {}
    }
    for _ in 0..10 {
        let probe = dir.join(temp_name(name, SEQ.fetch_add(1, Ordering::Relaxed)));
        match OpenOptions::new().write(true).create_new(true).mode(0o666).open(&probe) {
            Ok(f) => {
                let mode = f.metadata().ok().map(|m| m.permissions().mode() & 0o777);
                drop(f);
                let _ = std::fs::remove_file(&probe);
                return mode.map(std::fs::Permissions::from_mode);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(_) => return None,
        }
    }
    None
}

impl AtomicFile {
    /// Starts writing `path` through a temporary beside it; refuses a
    /// target that is a folder, a special file or a symbolic link, or a
    /// path that names a folder (`out/`). Removes stale temporaries of
    /// the same target.
    pub fn create(path: impl AsRef<Path>) -> Result<AtomicFile> {
        let path = path.as_ref().to_path_buf();
        check_output(&path)?;
        let name = path
            .file_name()
            .ok_or_else(|| Error::Output { path: path.clone(), what: "names a folder, not a file".into() })?
            .to_os_string();
        let dir = super::folder_of(&path).to_path_buf();
        // A few tries: a name may be taken, or a clean-up may take ours.
        for attempt in 0..100 {
            let n = SEQ.fetch_add(1, Ordering::Relaxed);
            let tmp = path.with_file_name(temp_name(&name, n));
            let file = {
                let mut l = live();
                if l.closing {
                    return Err(interrupted(&path));
                }
                let mut options = OpenOptions::new();
                options.read(true).write(true).create_new(true);
                // Private while written: the target's own permissions are
                // set just before the rename.
                #[cfg(unix)]
                std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
                match options.open(&tmp) {
                    Ok(f) => {
                        l.tmps.push(tmp.clone());
                        f
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && attempt < 99 => continue,
                    Err(e) => return Err(Error::io(&path, e)),
                }
            };
            let mut a = AtomicFile {
                path: path.clone(),
                tmp,
                file: Some(file),
                committed: false,
                removed: Vec::new(),
            };
            let Some(f) = a.file.as_ref() else { continue };
            match f.try_lock() {
                Ok(()) => {}
                // Another process's clean-up holds it and will remove it.
                Err(std::fs::TryLockError::WouldBlock) => continue,
                // No locks on this file system: written unprotected (and
                // no clean-up can tell a live temporary here either).
                Err(std::fs::TryLockError::Error(_)) => {}
            }
            // A clean-up may have removed the name between create and lock.
            let ours = f
                .metadata()
                .ok()
                .zip(std::fs::symlink_metadata(&a.tmp).ok())
                .is_some_and(|(m, p)| same_inode(&m, &p));
            if !ours {
                continue;
            }
            a.removed = remove_stale(&dir, &name, Some(&a.tmp));
            return Ok(a);
        }
        Err(Error::io(&path, std::io::Error::other("no temporary file could be made beside it")))
    }

    /// The target path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The temporary file's path.
    pub fn temp_path(&self) -> &Path {
        &self.tmp
    }

    /// The stale temporaries of the same target that the create removed
    /// (see [`remove_stale_temporaries`]).
    pub fn removed_stale(&self) -> &[PathBuf] {
        &self.removed
    }

    fn file(&mut self) -> std::io::Result<&mut File> {
        self.file.as_mut().ok_or_else(|| std::io::Error::other("file already committed"))
    }

    /// Makes what is written so far durable (`fdatasync`), ahead of the
    /// commit's own sync.
    fn sync_data(&mut self) -> std::io::Result<()> {
        self.file()?.sync_data()
    }

    /// Fsyncs the temporary, gives it the target's permissions (the old
    /// file's, or a plain create's) and renames it over the target
    /// (checked again: still no folder, special file or link); then fsyncs
    /// the folder.
    pub fn commit(mut self) -> Result<()> {
        let file = self.file.take().ok_or_else(|| interrupted(&self.path))?;
        file.sync_all().map_err(|e| Error::io(&self.path, e))?;
        check_target(&self.path)?;
        // Windows cannot rename an open file; elsewhere the lock is kept
        // until the temporary's name is gone.
        #[cfg(not(unix))]
        drop(file);
        {
            let mut l = live();
            if l.closing {
                return Err(interrupted(&self.path));
            }
            // Best effort: where it fails the file stays 0600, never wider.
            #[cfg(unix)]
            if let Some(p) = self
                .tmp
                .parent()
                .zip(self.path.file_name())
                .and_then(|(d, n)| permissions_for(&self.path, d, n))
            {
                let _ = file.set_permissions(p);
            }
            std::fs::rename(&self.tmp, &self.path).map_err(|e| Error::io(&self.path, e))?;
            self.committed = true;
            l.tmps.retain(|t| *t != self.tmp);
        }
        #[cfg(unix)]
        drop(file);
        // The rename itself is durable once the folder is synced.
        if let Some(d) =
            self.path.parent().filter(|d| !d.as_os_str().is_empty()).and_then(|d| File::open(d).ok())
        {
            let _ = d.sync_all();
        }
        Ok(())
    }
}

impl Write for AtomicFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file()?.write(buf)
    }
    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        self.file()?.write_all(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file()?.flush()
    }
}

impl std::io::Read for AtomicFile {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.file()?.read(buf)
    }
}

impl Seek for AtomicFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.file()?.seek(pos)
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            // Removed while still locked, so no clean-up races for it.
            let mut l = live();
            let removed = std::fs::remove_file(&self.tmp).is_ok();
            drop(self.file.take());
            if !removed {
                let _ = std::fs::remove_file(&self.tmp);
            }
            l.tmps.retain(|t| *t != self.tmp);
        }
    }
}

/// Writes a `.mlbvh` file: [`Writer::reserve`] room for the header, the
/// top-level tree and the block table (their sizes follow from the block
/// count), then the blocks as they are built, then [`Writer::finish`]
/// fills in the reserved part. Until `finish` returns, the data lives in a
/// temporary file beside the target ([`AtomicFile`]: its rules on what the
/// target may be apply), removed on error or drop.
pub struct Writer {
    path: PathBuf,
    out: Option<BufWriter<AtomicFile>>,
    pos: u64,
    /// Bytes made durable by [`SYNC_EVERY_BYTES`]' syncs.
    synced: u64,
    blocks: Option<u32>,
    entries: Vec<BlockEntry>,
    references: u64,
}

/// A block write syncs the file when this much has been written since the
/// last sync: a build's writer thread flushes as it goes, so the commit's
/// final sync waits for the tail only, not the whole file.
const SYNC_EVERY_BYTES: u64 = 64 << 20;

/// Nodes of the top-level tree over `blocks` blocks.
pub fn top_nodes(blocks: u32) -> u64 {
    (2 * blocks as u64).saturating_sub(1)
}

/// Where block sections start in a file of `blocks` blocks: after the
/// header, the top-level tree and the table, on a 4 KiB boundary.
pub fn blocks_start(blocks: u32) -> u64 {
    (256 + 32 * top_nodes(blocks) + 64 * blocks as u64).next_multiple_of(ALIGN)
}

impl Writer {
    /// Starts writing `path` (through `.NAME.mlbvh-tmp-PID-N`, see
    /// [`AtomicFile`]).
    pub fn create(path: impl AsRef<Path>) -> Result<Writer> {
        let file = AtomicFile::create(path)?;
        let path = file.path().to_path_buf();
        Ok(Writer {
            path,
            out: Some(BufWriter::with_capacity(4 << 20, file)),
            pos: 0,
            synced: 0,
            blocks: None,
            entries: Vec::new(),
            references: 0,
        })
    }

    /// The stale temporaries of the same target that the create removed.
    pub fn removed_stale(&self) -> &[PathBuf] {
        self.out.as_ref().map_or(&[], |o| o.get_ref().removed_stale())
    }

    /// Misuse of the writer's call order: an error, not a panic.
    fn misuse(&self, what: &str) -> Error {
        Error::Format { path: self.path.clone(), what: format!("writer used out of order: {what}") }
    }

    /// Reserves the header, top-level tree and table for `blocks` blocks;
    /// call once, before the first [`Writer::add_block`].
    pub fn reserve(&mut self, blocks: u32) -> Result<()> {
        if self.blocks.is_some() || self.pos != 0 {
            return Err(self.misuse("reserve is called once, first"));
        }
        self.blocks = Some(blocks);
        // In pieces: the reserved part grows with the block count.
        let zeros = vec![0u8; 1 << 16];
        let mut left = blocks_start(blocks);
        while left > 0 {
            let n = left.min(zeros.len() as u64);
            self.write(&zeros[..n as usize])?;
            left -= n;
        }
        Ok(())
    }

    fn write(&mut self, bytes: &[u8]) -> Result<()> {
        let Some(out) = self.out.as_mut() else { return Err(self.misuse("written after finish")) };
        out.write_all(bytes).map_err(|e| Error::io(&self.path, e))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Appends one block's tree; blocks are numbered in the order written.
    pub fn add_block(&mut self, nodes: &[Node], tris: &[BlockTriangle]) -> Result<u32> {
        let Some(reserved) = self.blocks else { return Err(self.misuse("reserve comes before add_block")) };
        if self.entries.len() as u64 >= reserved as u64 {
            return Err(self.misuse("more blocks than reserved"));
        }
        let offset = self.pos;
        let nb = bytemuck::cast_slice::<Node, u8>(nodes);
        let tb = bytemuck::cast_slice::<BlockTriangle, u8>(tris);
        let mut h = xxhash_rust::xxh3::Xxh3::new();
        h.update(nb);
        h.update(tb);
        self.write(nb)?;
        self.write(tb)?;
        let len = (nb.len() + tb.len()) as u64;
        let pad = offset + len.next_multiple_of(ALIGN) - self.pos;
        self.write(&vec![0u8; pad as usize])?;
        if self.pos - self.synced >= SYNC_EVERY_BYTES {
            let Some(out) = self.out.as_mut() else { return Err(self.misuse("written after finish")) };
            out.flush().and_then(|()| out.get_mut().sync_data()).map_err(|e| Error::io(&self.path, e))?;
            self.synced = self.pos;
        }
        let root = nodes.first().map_or(Aabb::EMPTY, |n| n.aabb());
        self.entries.push(BlockEntry {
            offset,
            length: len,
            triangles: distinct_ids(tris),
            references: tris.len() as u32,
            nodes: nodes.len() as u32,
            depth: crate::bvh::depth(nodes) as u32,
            min: root.min.to_array(),
            max: root.max.to_array(),
            checksum: h.digest(),
        });
        self.references += tris.len() as u64;
        Ok(self.entries.len() as u32 - 1)
    }

    /// Block table entries written so far.
    pub fn entries(&self) -> &[BlockEntry] {
        &self.entries
    }

    /// Writes the top-level tree, the table and the header, fsyncs and
    /// renames the file into place. `header` supplies the counts and
    /// options; offsets, checksums and block counts are filled in here.
    pub fn finish(mut self, top: &[Node], mut header: Header) -> Result<u64> {
        let Some(blocks) = self.blocks else { return Err(self.misuse("reserve comes before finish")) };
        if self.entries.len() as u64 != blocks as u64 {
            return Err(self.misuse("not every reserved block is written"));
        }
        if top.len() as u64 != top_nodes(blocks) {
            return Err(self.misuse("the top-level tree needs one leaf a block"));
        }
        let top_offset = 256u64;
        let top_bytes = bytemuck::cast_slice::<Node, u8>(top).to_vec();
        let table_offset = top_offset + top_bytes.len() as u64;
        let table = bytemuck::cast_slice::<BlockEntry, u8>(&self.entries).to_vec();
        header.magic = MAGIC;
        header.version = VERSION;
        header.blocks = self.entries.len() as u32;
        header.top_nodes = top.len() as u32;
        header.references = self.references;
        header.top_offset = top_offset;
        header.table_offset = table_offset;
        header.file_len = self.pos;
        header.top_checksum = checksum(&top_bytes);
        header.table_checksum = checksum(&table);
        header.checksum = header.compute_checksum();
        let Some(out) = self.out.take() else { return Err(self.misuse("finish is called once")) };
        let io = |e| Error::io(&self.path, e);
        // On any error the AtomicFile's drop removes the temporary.
        let mut file = out.into_inner().map_err(|e| io(e.into_error()))?;
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        file.write_all(bytemuck::bytes_of(&header)).map_err(io)?;
        file.write_all(&top_bytes).map_err(io)?;
        file.write_all(&table).map_err(io)?;
        file.commit()?;
        Ok(header.file_len)
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        // Unfinished: the buffer is dropped unwritten, and the temporary
        // removed by the AtomicFile's drop.
        if let Some(out) = self.out.take() {
            drop(out.into_parts());
        }
    }
}

/// Distinct triangle ids among `tris` (a block's triangles: its
/// references, spatial splits repeating some): by a bitmap over the ids'
/// range when that is not much larger than the block, else by sorting.
fn distinct_ids(tris: &[BlockTriangle]) -> u32 {
    let (lo, hi) = tris.iter().fold((u32::MAX, 0), |(lo, hi), t| (lo.min(t.id), hi.max(t.id)));
    if tris.is_empty() {
        return 0;
    }
    let range = (hi - lo) as usize + 1;
    if range <= 64 * tris.len() {
        let mut seen = vec![0u64; range.div_ceil(64)];
        for t in tris {
            let i = (t.id - lo) as usize;
            seen[i / 64] |= 1 << (i % 64);
        }
        return seen.iter().map(|w| w.count_ones()).sum();
    }
    let mut ids: Vec<u32> = tris.iter().map(|t| t.id).collect();
    ids.sort_unstable();
    ids.dedup();
    ids.len() as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both ways of counting (a bitmap over a narrow id range, a sort over
    /// a wide one) count each id once.
    #[test]
    fn distinct_ids_by_bitmap_and_by_sort() {
        let tri = |id: u32| BlockTriangle { id, ..bytemuck::Zeroable::zeroed() };
        assert_eq!(distinct_ids(&[]), 0);
        let narrow: Vec<BlockTriangle> = [5, 9, 5, 6, 9, 1000].map(tri).to_vec();
        assert_eq!(distinct_ids(&narrow), 4);
        let wide: Vec<BlockTriangle> = [0, u32::MAX, 7, 0, u32::MAX].map(tri).to_vec();
        assert_eq!(distinct_ids(&wide), 3);
        let many: Vec<BlockTriangle> = (0..10_000u32).map(|i| tri(i % 3000 + 100_000)).collect();
        assert_eq!(distinct_ids(&many), 3000);
    }
}
