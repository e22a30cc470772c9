//! Output files: never one of the inputs, room for them where it is
//! known, and no temporary left behind on a signal.

use std::path::{Path, PathBuf};

/// Refuses an output (given as `option`) that is one of `inputs`: writing
/// it would replace the input.
pub fn refuse_input(output: &Path, option: &str, inputs: &[PathBuf]) -> mlbvh::Result<()> {
    if let Some(i) = inputs.iter().find(|i| mlbvh::format::same_file(output, i)) {
        return Err(mlbvh::Error::Output {
            path: output.to_path_buf(),
            what: format!(
                "{option} names the input {} (writing it would replace that); name another file",
                i.display()
            ),
        });
    }
    // Writing the output removes leftover temporaries of its name.
    if let Some(i) = inputs.iter().find(|i| mlbvh::format::is_temporary_of(i, output)) {
        return Err(mlbvh::Error::Output {
            path: i.clone(),
            what: format!(
                "is named like a leftover temporary of {option} {}, which writing it removes; rename it",
                output.display()
            ),
        });
    }
    Ok(())
}

/// Bytes free to this user on the file system that holds `path`'s folder;
/// unknown where it reports no size at all (0 blocks: tmpfs `size=0`,
/// some FUSE file systems).
#[cfg(unix)]
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a NUL-terminated path and a statvfs to fill.
    if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 || st.f_blocks == 0 {
        return None;
    }
    Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

#[cfg(not(unix))]
pub fn free_bytes(_: &Path) -> Option<u64> {
    None
}

/// One notice line for each stale temporary a write removed.
pub fn notice_removed(paths: &[PathBuf]) {
    for p in paths {
        eprintln!("notice: removed stale temporary {}", p.display());
    }
}

/// On SIGTERM, SIGINT or SIGHUP: remove this process's temporary files
/// (a build's, a trace's, a render's), say so in one line, and exit with
/// 128 + the signal.
#[cfg(unix)]
pub fn clean_up_on_signals() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGTERM, SIGINT, SIGHUP]) else { return };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            let removed = mlbvh::format::remove_temporaries();
            let name = match sig {
                SIGTERM => "SIGTERM",
                SIGINT => "SIGINT",
                _ => "SIGHUP",
            };
            // An output already committed (render's .mlbvh) stays, whole.
            eprintln!(
                "mlbvh: error: stopped by {name}; its {removed} temporary file(s) removed \
                 (outputs already finished are kept)"
            );
            std::process::exit(128 + sig);
        }
    });
}
