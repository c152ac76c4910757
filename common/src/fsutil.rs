//! Process-wide file-creation settings.

/// Masks group and other write permission from every file and directory this process creates, whatever
/// the caller's umask: run directories, datasets and models are never writable by other users.
pub fn restrict_umask() {
    // SAFETY: umask only swaps the process's file-mode mask.
    unsafe {
        let old = libc::umask(0o077);
        libc::umask(old | 0o022);
    }
}
