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
//! - A destination is checked against every input of the command, resolved (symbolic links, `..`)
//!   and with parents: it may not be an input, hold one (a directory above it) or lie inside an input
//!   directory (a Minari dataset's `data/main_data.hdf5` is part of that input).
//! - A directory is replaced (`--force`) only if this program made it: every directory output carries
//!   a marker file, [`MARKER`], naming its kind, and only a directory with the same kind's marker (or an
//!   empty one) is replaced. The current directory and its parents, `/` and the home directory never
//!   are. What is replaced is moved aside, and removed only once the new directory is in place.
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
    #[error("{}: holds the input {}; choose an output path outside the command's inputs", path.display(), input.display())]
    HoldsInput { path: PathBuf, input: PathBuf },
    #[error("{}: is inside the input {}; choose an output path outside the command's inputs", path.display(), input.display())]
    InsideInput { path: PathBuf, input: PathBuf },
    #[error("{}: is {what}; prc never replaces it, --force or not: choose a new directory path", path.display())]
    Protected { path: PathBuf, what: &'static str },
    #[error("{}: was not made by prc (it is not empty and has no {MARKER} marker); --force replaces only a directory prc made: choose a new path, or remove it yourself", path.display())]
    NotOurs { path: PathBuf },
    #[error("{}: exists, and {} was not made by prc (it has no {MARKER} marker); prc replaces no file of yours: move it, or choose a new directory", path.display(), dir.display())]
    NotOursFile { path: PathBuf, dir: PathBuf },
    #[error("{}: was made by prc as {found}, not as {kind}; choose a new path", path.display())]
    OtherKind {
        path: PathBuf,
        found: String,
        kind: String,
    },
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
/// ancestor is a directory, it is none of `inputs` and lies inside none of them, and it does not exist
/// (or, with `Replace`, is a regular file; a symbolic link counts as what it points to).
pub fn check_file(path: &Path, existing: Existing, inputs: &[&Path]) -> Result<(), OutputError> {
    check_parent(path)?;
    check_inputs(path, inputs)?;
    match std::fs::metadata(path) {
        Ok(meta) => {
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

/// Checks that a directory of kind `kind` may be created at `path`: its parent exists, it is not, does
/// not hold and does not lie inside any of `inputs`, and it does not exist, or is empty, or (with
/// `Replace`) is a directory this program made as the same kind and not a protected one.
pub fn check_dir(
    path: &Path,
    existing: Existing,
    kind: &str,
    inputs: &[&Path],
) -> Result<(), OutputError> {
    check_parent(path)?;
    check_inputs(path, inputs)?;
    match std::fs::symlink_metadata(path) {
        Ok(meta) if meta.is_dir() => {
            if let Some(what) = protected(path) {
                return Err(OutputError::Protected {
                    path: path.to_path_buf(),
                    what,
                });
            }
            if is_empty_dir(path) {
                return Ok(());
            }
            if existing == Existing::Refuse {
                return Err(OutputError::Exists {
                    path: path.to_path_buf(),
                });
            }
            match read_marker(path) {
                None => Err(OutputError::NotOurs {
                    path: path.to_path_buf(),
                }),
                Some(found) if found != kind => Err(OutputError::OtherKind {
                    path: path.to_path_buf(),
                    found,
                    kind: kind.to_string(),
                }),
                Some(_) => Ok(()),
            }
        }
        Ok(meta) => Err(OutputError::NotDirectory {
            path: path.to_path_buf(),
            what: kind_of(&meta),
        }),
        Err(_) => Ok(()),
    }
}

/// The marker file every directory output carries: its content is `prc-output <kind>`.
pub const MARKER: &str = ".prc-output";

fn marker_text(kind: &str) -> String {
    format!("prc-output {kind}\n")
}

/// The kind named by `dir`'s marker, if it has one that this program wrote.
fn read_marker(dir: &Path) -> Option<String> {
    let path = dir.join(MARKER);
    // A marker is a small regular file; anything else (a fifo, say) is no marker and is not opened.
    if !std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_file() && m.len() < 256) {
        return None;
    }
    let text = std::fs::read_to_string(path).ok()?;
    let kind = text.strip_prefix("prc-output ")?.strip_suffix('\n')?;
    (!kind.is_empty() && !kind.contains(char::is_whitespace)).then(|| kind.to_string())
}

/// How the files `names` in the directory `dir` of kind `kind` may be written: replaced when an earlier
/// run of this program marked `dir` as that kind (see [`mark_dir`]), otherwise only where none exists
/// yet (a user's own file of the same name is never replaced). Refused outright when any is already
/// there in an unmarked directory, naming it.
pub fn files_dir(dir: &Path, kind: &str, names: &[&Path]) -> Result<Existing, OutputError> {
    match read_marker(dir) {
        Some(found) if found == kind => Ok(Existing::Replace),
        Some(found) => Err(OutputError::OtherKind {
            path: dir.to_path_buf(),
            found,
            kind: kind.to_string(),
        }),
        None => match names.iter().find(|n| std::fs::symlink_metadata(n).is_ok()) {
            Some(there) => Err(OutputError::NotOursFile {
                path: there.to_path_buf(),
                dir: dir.to_path_buf(),
            }),
            None => Ok(Existing::Refuse),
        },
    }
}

/// Makes `dir` (with missing parents) and marks it as an output directory of kind `kind`, so that a
/// later run may replace the files it writes there ([`files_dir`]).
pub fn mark_dir(dir: &Path, kind: &str) -> Result<(), OutputError> {
    if read_marker(dir).as_deref() == Some(kind) {
        return Ok(());
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    write_file(
        &dir.join(MARKER),
        Existing::Refuse,
        marker_text(kind).as_bytes(),
    )
}

fn is_empty_dir(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|mut d| d.next().is_none())
}

/// Why `dir` (an existing directory) may never be replaced, if it may not: the current directory or
/// one of its parents (`.`, `..`, ...), the root, or the home directory.
fn protected(dir: &Path) -> Option<&'static str> {
    let d = resolved(dir)?;
    if d.parent().is_none() {
        return Some("the root directory");
    }
    if std::env::var_os("HOME")
        .and_then(|h| resolved(Path::new(&h)))
        .is_some_and(|h| h == d)
    {
        return Some("the home directory");
    }
    if std::env::current_dir()
        .ok()
        .and_then(|c| resolved(&c))
        .is_some_and(|c| c.starts_with(&d))
    {
        return Some("the current directory or one of its parents");
    }
    None
}

/// `path` made absolute and resolved: the nearest existing ancestor canonicalised (symbolic links and
/// `..` resolved by the kernel), the missing rest appended with `.` and `..` taken lexically.
pub fn resolved(path: &Path) -> Option<PathBuf> {
    use std::path::Component;
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().ok()?.join(path)
    };
    let mut head = abs.as_path();
    let mut rest = Vec::new();
    let mut base = loop {
        if let Ok(c) = head.canonicalize() {
            break c;
        }
        let mut parts = head.components();
        rest.push(parts.next_back()?);
        head = parts.as_path();
    };
    for part in rest.into_iter().rev() {
        match part {
            Component::CurDir => {}
            Component::ParentDir => {
                base.pop();
            }
            other => base.push(other),
        }
    }
    Some(base)
}

/// Refuses an output that is an input, holds one, or lies inside an input directory.
fn check_inputs(path: &Path, inputs: &[&Path]) -> Result<(), OutputError> {
    let out = resolved(path);
    for input in inputs {
        if same_file(path, input) {
            return Err(OutputError::IsInput {
                path: path.to_path_buf(),
            });
        }
        let (Some(out), Some(inp)) = (&out, resolved(input)) else {
            continue;
        };
        if *out == inp {
            return Err(OutputError::IsInput {
                path: path.to_path_buf(),
            });
        }
        if inp.starts_with(out) {
            return Err(OutputError::HoldsInput {
                path: path.to_path_buf(),
                input: input.to_path_buf(),
            });
        }
        if out.starts_with(&inp) {
            return Err(OutputError::InsideInput {
                path: path.to_path_buf(),
                input: input.to_path_buf(),
            });
        }
    }
    Ok(())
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
        // The temporary keeps the destination's extension: writers that pick a format from the name
        // (the figures' bitmap encoder) see the right one.
        let suffix = match dest.extension() {
            Some(ext) => format!(".tmp.{}", ext.to_string_lossy()),
            None => ".tmp".to_string(),
        };
        let made = make_parents(dest)?;
        let tmp = match tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(&suffix)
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

/// A directory being filled: a hidden temporary directory beside its destination, holding the marker
/// of its kind from the start, renamed into place by [`PendingDir::commit`] and removed if dropped
/// before that.
pub struct PendingDir {
    tmp: Option<PathBuf>,
    dest: PathBuf,
    existing: Existing,
    kind: String,
    made: Vec<PathBuf>,
}

impl PendingDir {
    /// Checks `dest` (as [`check_dir`] with no inputs: the caller checks those before its work) and
    /// creates the temporary directory with its marker.
    pub fn create(dest: &Path, existing: Existing, kind: &str) -> Result<PendingDir, OutputError> {
        check_dir(dest, existing, kind, &[])?;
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
        let pending = PendingDir {
            tmp: Some(tmp),
            dest: dest.to_path_buf(),
            existing,
            kind: kind.to_string(),
            made,
        };
        std::fs::write(pending.path().join(MARKER), marker_text(kind)).map_err(io_err(dest))?;
        Ok(pending)
    }

    /// The temporary directory to fill.
    pub fn path(&self) -> &Path {
        self.tmp.as_ref().expect("not committed")
    }

    /// Renames the filled directory into place. Replacing (or filling an empty directory), the one there (checked again: made by
    /// this program as the same kind, or empty) is first moved aside, and removed only once the new one
    /// is in place; if that fails it is moved back. Otherwise an existing destination (even one made
    /// meanwhile) is an error.
    pub fn commit(mut self) -> Result<(), OutputError> {
        let tmp = self.tmp.take().expect("committed once");
        let result = (|| {
            let there = std::fs::symlink_metadata(&self.dest).is_ok();
            if there && (self.existing == Existing::Replace || is_empty_dir(&self.dest)) {
                check_dir(&self.dest, Existing::Replace, &self.kind, &[])?;
                let aside = aside_path(&self.dest);
                rename_noreplace(&self.dest, &aside)?;
                if let Err(e) = rename_noreplace(&tmp, &self.dest) {
                    let _ = rename_noreplace(&aside, &self.dest);
                    return Err(e);
                }
                sync_dir(&parent_of(&self.dest));
                // The new output is whole and in place: only now is the old one removed.
                if let Err(e) = std::fs::remove_dir_all(&aside) {
                    eprintln!(
                        "warning: {}: cannot remove the replaced output: {e}",
                        aside.display()
                    );
                }
                return Ok(());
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

/// A free hidden name beside `dest` for the directory a replacement moves aside.
fn aside_path(dest: &Path) -> PathBuf {
    let name = dest
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let parent = parent_of(dest);
    (0u32..)
        .map(|i| parent.join(format!(".{name}.replaced-{}-{i}", std::process::id())))
        .find(|p| std::fs::symlink_metadata(p).is_err())
        .expect("a free name")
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
        drop(PendingDir::create(&other, Existing::Refuse, "test").unwrap());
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
        let d = PendingDir::create(&dir.path().join("models"), Existing::Refuse, "test").unwrap();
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
        let d = PendingDir::create(&dest, Existing::Refuse, "test").unwrap();
        std::fs::write(d.path().join("a"), b"1").unwrap();
        assert!(!dest.exists());
        d.commit().unwrap();
        assert_eq!(std::fs::read(dest.join("a")).unwrap(), b"1");
        assert!(matches!(
            PendingDir::create(&dest, Existing::Refuse, "test"),
            Err(OutputError::Exists { .. })
        ));
        let d = PendingDir::create(&dest, Existing::Replace, "test").unwrap();
        std::fs::write(d.path().join("b"), b"2").unwrap();
        d.commit().unwrap();
        assert!(dest.join("b").exists() && !dest.join("a").exists());
        assert!(leftovers(dir.path()).is_empty());
    }

    #[test]
    fn only_a_directory_prc_made_as_the_same_kind_or_an_empty_one_is_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let fill = |dest: &Path, existing, kind| -> Result<(), OutputError> {
            let d = PendingDir::create(dest, existing, kind)?;
            std::fs::write(d.path().join("new"), b"1").unwrap();
            d.commit()
        };
        // A user's directory with files: refused, forced or not, and left whole.
        let user = dir.path().join("user");
        std::fs::create_dir(&user).unwrap();
        std::fs::write(user.join("mine"), b"keep").unwrap();
        let e = fill(&user, Existing::Replace, "models").unwrap_err();
        assert!(matches!(e, OutputError::NotOurs { .. }), "{e}");
        assert!(e.to_string().contains(MARKER), "{e}");
        assert_eq!(std::fs::read(user.join("mine")).unwrap(), b"keep");
        // An empty one is filled without --force and gets the marker.
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        fill(&empty, Existing::Refuse, "models").unwrap();
        assert_eq!(read_marker(&empty).as_deref(), Some("models"));
        // prc's own: replaced as the same kind, refused as another.
        let e = fill(&empty, Existing::Replace, "minari").unwrap_err();
        assert!(matches!(e, OutputError::OtherKind { .. }), "{e}");
        fill(&empty, Existing::Replace, "models").unwrap();
        // A marker that is not prc's text does not count.
        std::fs::write(user.join(MARKER), b"something else").unwrap();
        assert!(fill(&user, Existing::Replace, "models").is_err());
        assert!(
            leftovers(dir.path()).is_empty(),
            "{:?}",
            leftovers(dir.path())
        );
    }

    #[test]
    fn an_output_that_is_holds_or_lies_in_an_input_is_refused_however_it_is_spelled() {
        let dir = tempfile::tempdir().unwrap();
        let inputs = dir.path().join("in");
        let minari = inputs.join("mds");
        std::fs::create_dir_all(minari.join("data")).unwrap();
        let data = inputs.join("d.hdf5");
        std::fs::write(&data, b"x").unwrap();
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(&inputs, &link).unwrap();
        let holds = |e: Result<(), OutputError>| matches!(e, Err(OutputError::HoldsInput { .. }));
        let inside = |e: Result<(), OutputError>| matches!(e, Err(OutputError::InsideInput { .. }));
        assert!(holds(check_dir(&inputs, Existing::Replace, "k", &[&data])));
        assert!(holds(check_dir(&link, Existing::Replace, "k", &[&data])));
        assert!(holds(check_dir(
            &minari.join("data/../.."),
            Existing::Replace,
            "k",
            &[&data]
        )));
        assert!(holds(check_dir(
            &dir.path().join("new/.."),
            Existing::Replace,
            "k",
            &[&data]
        )));
        assert!(inside(check_file(
            &minari.join("data/main_data.hdf5"),
            Existing::Replace,
            &[&minari]
        )));
        assert!(inside(check_file(
            &link.join("mds/data/metadata.json"),
            Existing::Replace,
            &[&minari]
        )));
        assert!(inside(check_dir(
            &minari.join("data"),
            Existing::Replace,
            "k",
            &[&minari]
        )));
        assert!(matches!(
            check_file(&link.join("d.hdf5"), Existing::Replace, &[&data]),
            Err(OutputError::IsInput { .. })
        ));
        assert!(check_file(&inputs.join("other.hdf5"), Existing::Replace, &[&data]).is_ok());
        // The root and the home directory are never replaced.
        for p in [Path::new("/"), Path::new("/..")] {
            let e = check_dir(p, Existing::Replace, "k", &[]).unwrap_err();
            assert!(matches!(e, OutputError::Protected { .. }), "{e}");
        }
        if let Some(home) = std::env::var_os("HOME").filter(|h| Path::new(h).is_dir()) {
            let e = check_dir(Path::new(&home), Existing::Replace, "k", &[]).unwrap_err();
            assert!(matches!(e, OutputError::Protected { .. }), "{e}");
        }
    }

    #[test]
    fn a_replaced_directory_is_moved_back_when_the_new_one_cannot_go_in() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("models");
        let d = PendingDir::create(&dest, Existing::Refuse, "k").unwrap();
        std::fs::write(d.path().join("old"), b"1").unwrap();
        d.commit().unwrap();
        let d = PendingDir::create(&dest, Existing::Replace, "k").unwrap();
        // The temporary vanishes before the commit: the rename in fails, the old output stays.
        std::fs::remove_dir_all(d.path()).unwrap();
        assert!(d.commit().is_err());
        assert_eq!(std::fs::read(dest.join("old")).unwrap(), b"1");
        assert!(
            leftovers(dir.path()).is_empty(),
            "{:?}",
            leftovers(dir.path())
        );
    }

    #[test]
    fn files_in_a_directory_prc_did_not_mark_are_never_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let scripts = dir.path().join("slurm");
        let submit = scripts.join("submit.sh");
        assert_eq!(
            files_dir(&scripts, "slurm", &[&submit]).unwrap(),
            Existing::Refuse
        );
        std::fs::create_dir(&scripts).unwrap();
        std::fs::write(&submit, b"mine").unwrap();
        let e = files_dir(&scripts, "slurm", &[&submit]).unwrap_err();
        assert!(matches!(e, OutputError::NotOursFile { .. }), "{e}");
        std::fs::remove_file(&submit).unwrap();
        mark_dir(&scripts, "slurm").unwrap();
        std::fs::write(&submit, b"prc's").unwrap();
        assert_eq!(
            files_dir(&scripts, "slurm", &[&submit]).unwrap(),
            Existing::Replace
        );
        mark_dir(&scripts, "slurm").unwrap();
        assert!(matches!(
            files_dir(&scripts, "other", &[&submit]),
            Err(OutputError::OtherKind { .. })
        ));
    }
}
