//! One writer per run directory: two processes training into one directory (two `train --resume DIR`,
//! two offline runs of one `--run-dir`) would interleave their checkpoints and logs. The lock is an
//! advisory `flock` on `DIR/.lock` (holding the writer's pid, for the message); it goes with the process,
//! so a `kill -9` leaves none behind.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result, bail};

/// Takes the lock of `dir` (which exists) for as long as the returned file lives; `what` names the
/// writer in the message another one gets.
pub fn lock(dir: &Path, what: &str) -> Result<std::fs::File> {
    lock_file(&dir.join(".lock"), dir, what)
}

/// The lock of a directory that may be removed and made again while it is held (a run that died before
/// its first checkpoint starts over): a sibling file `PARENT/.NAME.lock`, which outlives the directory.
pub fn lock_beside(dir: &Path, what: &str) -> Result<std::fs::File> {
    lock_file(&path_beside(dir)?, dir, what)
}

/// `PARENT/.NAME.lock` of `dir`, its parent made if missing.
fn path_beside(dir: &Path) -> Result<std::path::PathBuf> {
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent)
        .with_context(|| format!("{}: cannot create", parent.display()))?;
    let name = dir
        .file_name()
        .map_or_else(|| "run".into(), |n| n.to_string_lossy().into_owned());
    Ok(parent.join(format!(".{name}.lock")))
}

fn lock_file(path: &Path, dir: &Path, what: &str) -> Result<std::fs::File> {
    match try_lock_file(path)? {
        Ok(file) => Ok(file),
        Err(holder) => bail!(
            "{}: another {what} is writing this run{holder}; wait for it to end or stop it",
            dir.display()
        ),
    }
}

/// The lock file at `path`, taken and holding this pid; or, when another process holds it, " (pid P)"
/// naming it (empty when it names none).
fn try_lock_file(path: &Path) -> Result<Result<std::fs::File, String>> {
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("{}: cannot create", path.display()))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(path).unwrap_or_default();
            return Ok(Err(match holder.trim() {
                "" => String::new(),
                pid => format!(" (pid {pid})"),
            }));
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("{}: cannot lock", path.display()));
        }
    }
    file.set_len(0)?;
    write!(file, "{}", std::process::id())?;
    Ok(Ok(file))
}

/// As [`lock_beside`], but waits while another process holds the lock (a second sweep on the same
/// directory waits for the first one's job instead of failing), looking twice a second; a SIGINT or
/// SIGTERM ends the wait with [`crate::run::interrupt::Stopped`].
pub fn wait_beside(dir: &Path, what: &str) -> Result<std::fs::File> {
    let path = path_beside(dir)?;
    let mut said = false;
    loop {
        match try_lock_file(&path)? {
            Ok(file) => return Ok(file),
            Err(holder) => {
                if !said {
                    tracing::info!(
                        "{}: another process runs this {what}{holder}; waiting for it",
                        dir.display()
                    );
                    said = true;
                }
            }
        }
        if let Some(signal) = crate::run::interrupt::requested() {
            return Err(crate::run::interrupt::Stopped::new(
                signal,
                format!("stopped while waiting for {}", dir.display()),
            )
            .into());
        }
        std::thread::sleep(std::time::Duration::from_millis(500));
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_second_writer_is_refused_until_the_first_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let first = super::lock(dir.path(), "test").unwrap();
        let e = super::lock(dir.path(), "test").unwrap_err().to_string();
        assert!(
            e.contains("another test is writing this run")
                && e.contains(&std::process::id().to_string()),
            "{e}"
        );
        drop(first);
        super::lock(dir.path(), "test").unwrap();
    }

    #[test]
    fn a_waiting_writer_takes_the_lock_once_the_first_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let job = dir.path().join("job");
        let first = super::lock_beside(&job, "test").unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        let waiter = {
            let job = job.clone();
            std::thread::spawn(move || {
                let got = super::wait_beside(&job, "test").unwrap();
                tx.send(()).unwrap();
                got
            })
        };
        // flock is per open file: the waiter's own open of the file is refused while `first` holds it.
        std::thread::sleep(std::time::Duration::from_millis(700));
        assert!(rx.try_recv().is_err(), "it waits while the lock is held");
        drop(first);
        rx.recv_timeout(std::time::Duration::from_secs(10))
            .expect("it takes the lock once let go");
        let _held = waiter.join().unwrap();
        assert!(super::lock_beside(&job, "test").is_err());
    }
}
