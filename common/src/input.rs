//! Every input file prc reads is opened here, under one rule: only a regular file is read. A fifo would
//! block the reader forever and a device would be read without end, so the file is opened without
//! blocking (`O_NONBLOCK`, which a fifo with no writer honours at once), checked with `fstat` on the
//! open descriptor (no race between the check and the read), and refused with its path and what it is.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("{}: is {what}, not a regular file; expected a file to read", path.display())]
    NotRegular { path: PathBuf, what: &'static str },
    #[error("{}: cannot read: {reason}", path.display())]
    Io { path: PathBuf, reason: String },
}

impl InputError {
    /// What is wrong, without the path (for errors that name the path themselves).
    pub fn reason(&self) -> String {
        match self {
            InputError::NotRegular { what, .. } => format!("is {what}, not a regular file"),
            InputError::Io { reason, .. } => reason.clone(),
        }
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> InputError + '_ {
    move |e| InputError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// Opens `path` for reading if it is a regular file (a symbolic link counts as what it points to).
pub fn open(path: &Path) -> Result<File, InputError> {
    use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
    let file = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(io(path))?;
    let t = file.metadata().map_err(io(path))?.file_type();
    let what = if t.is_file() {
        None
    } else if t.is_dir() {
        Some("a directory")
    } else if t.is_fifo() {
        Some("a fifo")
    } else if t.is_socket() {
        Some("a socket")
    } else {
        Some("a device")
    };
    if let Some(what) = what {
        return Err(InputError::NotRegular {
            path: path.to_path_buf(),
            what,
        });
    }
    // A regular file never blocks; clear the flag so that the descriptor behaves as an ordinary one.
    // SAFETY: fcntl on a descriptor this function owns; it changes only that descriptor's flags.
    unsafe {
        use std::os::fd::AsRawFd;
        let fd = file.as_raw_fd();
        let flags = libc::fcntl(fd, libc::F_GETFL);
        if flags >= 0 {
            libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK);
        }
    }
    Ok(file)
}

/// Checks that `path` is a regular file that can be opened, for readers that open files by name
/// themselves (HDF5).
pub fn check(path: &Path) -> Result<(), InputError> {
    open(path).map(drop)
}

/// The bytes of the regular file `path`.
pub fn read(path: &Path) -> Result<Vec<u8>, InputError> {
    let mut bytes = Vec::new();
    open(path)?.read_to_end(&mut bytes).map_err(io(path))?;
    Ok(bytes)
}

/// The text of the regular file `path` (UTF-8).
pub fn read_to_string(path: &Path) -> Result<String, InputError> {
    let mut text = String::new();
    open(path)?.read_to_string(&mut text).map_err(io(path))?;
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_regular_files_are_read_and_a_fifo_does_not_block() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("f");
        std::fs::write(&file, b"text").unwrap();
        assert_eq!(read_to_string(&file).unwrap(), "text");
        let fifo = dir.path().join("fifo");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        // SAFETY: a valid NUL-terminated path.
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        for (p, what) in [
            (fifo.as_path(), "a fifo"),
            (dir.path(), "a directory"),
            (Path::new("/dev/zero"), "a device"),
        ] {
            let e = read(p).unwrap_err().to_string();
            assert!(e.contains(what) && e.contains(p.to_str().unwrap()), "{e}");
        }
        let e = read(&dir.path().join("missing")).unwrap_err().to_string();
        assert!(e.contains("missing") && e.contains("cannot read"), "{e}");
    }
}
