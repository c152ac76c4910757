//! Every file and directory prc writes goes through here, under one rule: an output appears whole or not
//! at all, and never replaces anything it was not asked to.
//!
//! - It is written to a hidden temporary beside its destination (same filesystem, so the final rename is
//!   atomic), synced, then renamed into place, and the directory synced after the rename.
//! - An existing destination is refused (`Existing::Refuse`, what a user's `--out` gets) unless
//!   replacing was asked for (`Existing::Replace`: `--force`, or a run's own files such as its
//!   checkpoint); without replacing, the rename itself refuses to clobber (`renameat2(RENAME_NOREPLACE)`
//!   through `tempfile`'s `persist_noclobber`), so a file created meanwhile is not overwritten either.
//! - Only regular files are ever replaced: a directory, a device (`/dev/full`), a fifo or a socket at the
//!   destination is an error, `--force` or not.
//! - A destination that is one of the command's inputs is an error.
//! - Missing parent directories are created when writing starts (as `mkdir -p`), and removed again if
//!   the output is abandoned.
//! - The temporary is removed on every exit path: on error, on drop, and on SIGINT/SIGTERM (the
//!   process's signal handling calls [`remove_pending`] before it exits).

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// What to do when an output's destination exists.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Existing {
    /// Refuse (the default for every path a user names).
    #[default]
    Refuse,
    /// Replace it, if it is a regular file (or, for directories, a directory).
    Replace,
}

impl Existing {
    /// `--force` on a command line.
    pub fn from_force(force: bool) -> Existing {
        if force {
            Existing::Replace
        } else {
            Existing::Refuse
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{}: already exists; choose a new path, or pass --force to replace it", path.display())]
    Exists { path: PathBuf },
    #[error("{}: is {what}, not a regular file; refusing to write there", path.display())]
    NotRegular { path: PathBuf, what: &'static str },
    #[error("{}: is {what}, not a directory; choose a new directory path", path.display())]
    NotDirectory { path: PathBuf, what: &'static str },
    #[error("{}: is also an input of this command; choose another output path", path.display())]
    IsInput { path: PathBuf },
    #[error("{}: {} is not a directory", path.display(), dir.display())]
    NoDirectory { path: PathBuf, dir: PathBuf },
    #[error("{}: cannot write: {reason}", path.display())]
    Io { path: PathBuf, reason: String },
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> OutputError + '_ {
    move |e| OutputError::Io {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

/// What kind of thing `meta` describes, in words.
fn kind_of(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_block_device() || t.is_char_device() {
        "a device"
    } else if t.is_fifo() {
        "a fifo"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_symlink() {
        "a symbolic link"
    } else {
        "a regular file"
    }
}

/// The directory an output goes into ("." for a bare file name).
fn parent_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Checks that the nearest existing ancestor of `path`'s directory is a directory (so the missing
/// ones can be made).
fn check_parent(path: &Path) -> Result<(), OutputError> {
    let mut dir = parent_of(path);
    loop {
        match std::fs::metadata(&dir) {
            Ok(m) if m.is_dir() => return Ok(()),
            Ok(_) => {
                return Err(OutputError::NoDirectory {
                    path: path.to_path_buf(),
                    dir,
                });
            }
            Err(_) => match dir.parent() {
                Some(p) if !p.as_os_str().is_empty() => dir = p.to_path_buf(),
                _ => return Ok(()),
            },
        }
    }
}

/// Creates the missing directories above `path`; returns those it made, outermost first.
fn make_parents(path: &Path) -> Result<Vec<PathBuf>, OutputError> {
    let mut missing = vec![];
    let mut dir = parent_of(path);
    while !dir.exists() {
        missing.push(dir.clone());
        match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => dir = p.to_path_buf(),
            _ => break,
        }
    }
    missing.reverse();
    for d in &missing {
        std::fs::create_dir(d).map_err(io_err(path))?;
    }
    Ok(missing)
}

/// Removes the directories `make_parents` made, innermost first, if they are empty.
fn remove_parents(made: &[PathBuf]) {
    for d in made.iter().rev() {
        let _ = std::fs::remove_dir(d);
    }
}

/// Checks, before any work is done, that a file may be written at `path`: the nearest existing
/// ancestor is a directory, it is none of `inputs`, and it does not exist (or, with `Replace`, is a
/// regular file; a symbolic link counts as what it points to).
pub fn check_file(path: &Path, existing: Existing, inputs: &[&Path]) -> Result<(), OutputError> {
    check_parent(path)?;
    match std::fs::metadata(path) {
        Ok(meta) => {
            for input in inputs {
                if same_file(path, input) {
                    return Err(OutputError::IsInput {
                        path: path.to_path_buf(),
                    });
                }
            }
            if !meta.file_type().is_file() {
                return Err(OutputError::NotRegular {
                    path: path.to_path_buf(),
                    what: kind_of(&meta),
                });
            }
            if existing == Existing::Refuse {
                return Err(OutputError::Exists {
                    path: path.to_path_buf(),
                });
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            // A dangling symbolic link: writing would follow it somewhere else.
            if std::fs::symlink_metadata(path).is_ok() {
                return Err(OutputError::NotRegular {
                    path: path.to_path_buf(),
                    what: "a dangling symbolic link",
                });
            }
            Ok(())
        }
        Err(e) => Err(io_err(path)(e)),
    }
}

/// Checks that a directory may be created at `path` (its parent exists; it does not, or with `Replace`
/// it is a directory).
pub fn check_dir(path: &Path, existing: Existing) -> Result<(), OutputError> {
    check_parent(path)?;
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.is_dir() && existing == Existing::Replace => Ok(()),
        Ok(meta) if meta.is_dir() => Err(OutputError::Exists {
            path: path.to_path_buf(),
        }),
        Ok(meta) => Err(OutputError::NotDirectory {
            path: path.to_path_buf(),
            what: kind_of(&meta),
        }),
        Err(_) => Ok(()),
    }
}

fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

/// Temporaries that exist right now, for [`remove_pending`].
static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn register(path: &Path) {
    PENDING
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(path.to_path_buf());
}

fn unregister(path: &Path) {
    let mut pending = PENDING.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(i) = pending.iter().position(|p| p == path) {
        pending.swap_remove(i);
    }
}

/// Removes every temporary file and directory still being written: what a process stopped by a signal
/// calls before it exits, so that nothing half-written stays behind.
pub fn remove_pending() {
    // try_lock: a signal may arrive while this thread holds the lock; then leave the files.
    if let Ok(pending) = PENDING.try_lock() {
        for p in pending.iter() {
            if p.is_dir() {
                let _ = std::fs::remove_dir_all(p);
            } else {
                let _ = std::fs::remove_file(p);
            }
        }
    }
}

/// A file being written: a hidden temporary beside its destination, renamed into place by
/// [`PendingFile::commit`] and removed if dropped before that.
pub struct PendingFile {
    tmp: Option<tempfile::NamedTempFile>,
    dest: PathBuf,
    existing: Existing,
    made: Vec<PathBuf>,
}

impl PendingFile {
    /// Checks `dest` (as [`check_file`] with no inputs) and creates the temporary.
    pub fn create(dest: &Path, existing: Existing) -> Result<PendingFile, OutputError> {
        check_file(dest, existing, &[])?;
        let name = dest
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let made = make_parents(dest)?;
        let tmp = match tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempfile_in(parent_of(dest))
        {
            Ok(t) => t,
            Err(e) => {
                remove_parents(&made);
                return Err(io_err(dest)(e));
            }
        };
        register(tmp.path());
        Ok(PendingFile {
            tmp: Some(tmp),
            dest: dest.to_path_buf(),
            existing,
            made,
        })
    }

    /// The temporary's path (for writers that open files by name, such as HDF5's).
    pub fn path(&self) -> &Path {
        self.tmp.as_ref().expect("not committed").path()
    }

    pub fn file(&mut self) -> &mut File {
        self.tmp.as_mut().expect("not committed").as_file_mut()
    }

    pub fn dest(&self) -> &Path {
        &self.dest
    }

    /// Syncs the temporary, renames it to the destination (refusing to clobber one unless replacing
    /// was asked for, and then only a regular file), and syncs the directory.
    pub fn commit(mut self) -> Result<(), OutputError> {
        let tmp = self.tmp.take().expect("committed once");
        let tmp_path = tmp.path().to_path_buf();
        let result = (|| {
            tmp.as_file().sync_all().map_err(io_err(&self.dest))?;
            let persisted = match self.existing {
                Existing::Refuse => tmp.persist_noclobber(&self.dest),
                Existing::Replace => {
                    check_file(&self.dest, Existing::Replace, &[])?;
                    tmp.persist(&self.dest)
                }
            };
            match persisted {
                Ok(_) => Ok(()),
                Err(e) if e.error.kind() == std::io::ErrorKind::AlreadyExists => {
                    // e.file drops here and removes the temporary.
                    Err(OutputError::Exists {
                        path: self.dest.clone(),
                    })
                }
                Err(e) => Err(io_err(&self.dest)(e.error)),
            }
        })();
        unregister(&tmp_path);
        if result.is_err() {
            remove_parents(&std::mem::take(&mut self.made));
        }
        result?;
        self.made.clear();
        sync_dir(&parent_of(&self.dest));
        Ok(())
    }
}

impl Drop for PendingFile {
    fn drop(&mut self) {
        if let Some(tmp) = self.tmp.take() {
            unregister(tmp.path());
            drop(tmp); // NamedTempFile removes itself on drop.
            remove_parents(&self.made);
        }
    }
}

/// Syncs a directory's entries (a rename in it lasts a crash); failures are not errors (some
/// filesystems refuse to sync a directory).
fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes `bytes` to `dest` as one atomic output.
pub fn write_file(dest: &Path, existing: Existing, bytes: &[u8]) -> Result<(), OutputError> {
    let mut out = PendingFile::create(dest, existing)?;
    out.file().write_all(bytes).map_err(io_err(dest))?;
    out.commit()
}

/// A directory being filled: a hidden temporary directory beside its destination, renamed into place
/// by [`PendingDir::commit`] and removed if dropped before that.
pub struct PendingDir {
    tmp: Option<PathBuf>,
    dest: PathBuf,
    existing: Existing,
    made: Vec<PathBuf>,
}

impl PendingDir {
    pub fn create(dest: &Path, existing: Existing) -> Result<PendingDir, OutputError> {
        check_dir(dest, existing)?;
        let name = dest
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let made = make_parents(dest)?;
        let tmp = match tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempdir_in(parent_of(dest))
        {
            Ok(t) => t.keep(),
            Err(e) => {
                remove_parents(&made);
                return Err(io_err(dest)(e));
            }
        };
        register(&tmp);
        Ok(PendingDir {
            tmp: Some(tmp),
            dest: dest.to_path_buf(),
            existing,
            made,
        })
    }

    /// The temporary directory to fill.
    pub fn path(&self) -> &Path {
        self.tmp.as_ref().expect("not committed")
    }

    /// Renames the filled directory into place. Replacing, an existing directory is removed first;
    /// otherwise an existing destination (even one made meanwhile) is an error.
    pub fn commit(mut self) -> Result<(), OutputError> {
        let tmp = self.tmp.take().expect("committed once");
        let result = (|| {
            if self.existing == Existing::Replace && self.dest.is_dir() {
                std::fs::remove_dir_all(&self.dest).map_err(io_err(&self.dest))?;
            }
            rename_noreplace(&tmp, &self.dest)
        })();
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
            remove_parents(&std::mem::take(&mut self.made));
        }
        unregister(&tmp);
        result?;
        self.made.clear();
        sync_dir(&parent_of(&self.dest));
        Ok(())
    }
}

impl Drop for PendingDir {
    fn drop(&mut self) {
        if let Some(tmp) = self.tmp.take() {
            unregister(&tmp);
            let _ = std::fs::remove_dir_all(&tmp);
            remove_parents(&self.made);
        }
    }
}

/// Moves a finished directory `from` to the new path `to` (never over anything there), then syncs
/// `to`'s parent so that the rename survives a crash.
pub fn install_dir(from: &Path, to: &Path) -> Result<(), OutputError> {
    rename_noreplace(from, to)?;
    sync_dir(&parent_of(to));
    Ok(())
}

/// rename(2) that fails with `Exists` instead of replacing the destination (Linux `renameat2` with
/// `RENAME_NOREPLACE`).
fn rename_noreplace(from: &Path, to: &Path) -> Result<(), OutputError> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        CString::new(p.as_os_str().as_bytes()).map_err(|e| io_err(to)(std::io::Error::other(e)))
    };
    let (f, t) = (c(from)?, c(to)?);
    // SAFETY: both are valid NUL-terminated paths; renameat2 reads them and touches nothing else.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            f.as_ptr(),
            libc::AT_FDCWD,
            t.as_ptr(),
            libc::RENAME_NOREPLACE,
        )
    };
    if rc == 0 {
        return Ok(());
    }
    let e = std::io::Error::last_os_error();
    if e.kind() == std::io::ErrorKind::AlreadyExists {
        // An empty directory at the destination also reports EEXIST/ENOTEMPTY: either way, refused.
        return Err(OutputError::Exists {
            path: to.to_path_buf(),
        });
    }
    Err(io_err(to)(e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn leftovers(dir: &Path) -> Vec<String> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect()
    }

    #[test]
    fn a_new_file_is_written_and_an_existing_one_is_refused_unless_replacing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.json");
        write_file(&p, Existing::Refuse, b"one").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"one");
        let e = write_file(&p, Existing::Refuse, b"two").unwrap_err();
        assert!(matches!(e, OutputError::Exists { .. }), "{e}");
        assert!(e.to_string().contains("out.json") && e.to_string().contains("--force"));
        assert_eq!(std::fs::read(&p).unwrap(), b"one", "left as it was");
        write_file(&p, Existing::Replace, b"three").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"three");
        assert!(
            leftovers(dir.path()).is_empty(),
            "{:?}",
            leftovers(dir.path())
        );
    }

    #[test]
    fn a_file_created_while_writing_is_not_clobbered() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out");
        let mut pending = PendingFile::create(&p, Existing::Refuse).unwrap();
        pending.file().write_all(b"mine").unwrap();
        std::fs::write(&p, b"someone else's").unwrap();
        assert!(matches!(pending.commit(), Err(OutputError::Exists { .. })));
        assert_eq!(std::fs::read(&p).unwrap(), b"someone else's");
        assert!(leftovers(dir.path()).is_empty());
    }

    #[test]
    fn non_regular_destinations_and_inputs_are_refused_even_when_replacing() {
        let dir = tempfile::tempdir().unwrap();
        for (path, what) in [
            (PathBuf::from("/dev/null"), "a device"),
            (dir.path().to_path_buf(), "a directory"),
        ] {
            let e = check_file(&path, Existing::Replace, &[]).unwrap_err();
            assert!(e.to_string().contains(what), "{e}");
        }
        let input = dir.path().join("data.hdf5");
        std::fs::write(&input, b"x").unwrap();
        let e = check_file(&input, Existing::Replace, &[&input]).unwrap_err();
        assert!(matches!(e, OutputError::IsInput { .. }), "{e}");
        let dangling = dir.path().join("link");
        std::os::unix::fs::symlink(dir.path().join("nowhere"), &dangling).unwrap();
        assert!(check_file(&dangling, Existing::Refuse, &[]).is_err());
        let file = dir.path().join("plain");
        std::fs::write(&file, b"").unwrap();
        let e = check_file(&file.join("below/f"), Existing::Refuse, &[]).unwrap_err();
        assert!(matches!(e, OutputError::NoDirectory { .. }), "{e}");
    }

    #[test]
    fn missing_directories_are_made_and_taken_away_again_if_the_output_is_abandoned() {
        let dir = tempfile::tempdir().unwrap();
        let deep = dir.path().join("a/b/out.json");
        write_file(&deep, Existing::Refuse, b"x").unwrap();
        assert_eq!(std::fs::read(&deep).unwrap(), b"x");
        let other = dir.path().join("c/d/models");
        drop(PendingDir::create(&other, Existing::Refuse).unwrap());
        drop(PendingFile::create(&dir.path().join("e/f"), Existing::Refuse).unwrap());
        let mut left: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            vec!["a"],
            "only the written output's directories stay"
        );
    }

    #[test]
    fn a_dropped_or_abandoned_output_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out");
        {
            let mut pending = PendingFile::create(&p, Existing::Refuse).unwrap();
            pending.file().write_all(b"half").unwrap();
        }
        let d = PendingDir::create(&dir.path().join("models"), Existing::Refuse).unwrap();
        std::fs::write(d.path().join("a"), b"x").unwrap();
        assert_eq!(leftovers(dir.path()).len(), 1);
        drop(d);
        assert!(
            leftovers(dir.path()).is_empty(),
            "{:?}",
            leftovers(dir.path())
        );
        assert!(!p.exists() && !dir.path().join("models").exists());
        // (The removal on SIGTERM is tested through the binaries: tests/tests/bad_input.rs.)
    }

    #[test]
    fn a_directory_appears_whole_and_is_not_replaced_unless_asked() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("models");
        let d = PendingDir::create(&dest, Existing::Refuse).unwrap();
        std::fs::write(d.path().join("a"), b"1").unwrap();
        assert!(!dest.exists());
        d.commit().unwrap();
        assert_eq!(std::fs::read(dest.join("a")).unwrap(), b"1");
        assert!(matches!(
            PendingDir::create(&dest, Existing::Refuse),
            Err(OutputError::Exists { .. })
        ));
        let d = PendingDir::create(&dest, Existing::Replace).unwrap();
        std::fs::write(d.path().join("b"), b"2").unwrap();
        d.commit().unwrap();
        assert!(dest.join("b").exists() && !dest.join("a").exists());
        assert!(leftovers(dir.path()).is_empty());
    }
}
