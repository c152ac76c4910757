//! File helpers: atomic writes (temporary file in the same directory, fsync, rename), so that a crash or a
//! full disk never leaves a partial file under the final name.

use std::io::Write;
use std::path::Path;

use crate::data::d4rl::temp_path;

pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temp_path(path);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Masks group and other write permission from every file and directory this process creates, whatever
/// the caller's umask: run directories, datasets and models are never writable by other users.
pub fn restrict_umask() {
    // SAFETY: umask only swaps the process's file-mode mask.
    unsafe {
        let old = libc::umask(0o077);
        libc::umask(old | 0o022);
    }
}
