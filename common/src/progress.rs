//! An actor incarnation's progress in a 32-byte memory-mapped file of the run directory
//! (`actors/actor-ID-INCARNATION.progress`). The actor stores how many transition rows it has written into
//! messages after every vector step (one atomic store into the page cache, no syscall), so after a `kill -9`
//! the learner can tell exactly how many rows died in flight: those written, less those it received.

use std::fs::OpenOptions;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use memmap2::MmapMut;

const MAGIC: u64 = u64::from_le_bytes(*b"PRCPROG1");
const LEN: usize = 32;

/// `actors/actor-ID-INCARNATION.progress` under `run_dir`.
pub fn progress_path(run_dir: &Path, actor_id: u32, incarnation: u32) -> PathBuf {
    run_dir
        .join("actors")
        .join(format!("actor-{actor_id}-{incarnation}.progress"))
}

/// The writing side, held by the actor for its lifetime.
pub struct ProgressWriter {
    map: MmapMut,
}

impl ProgressWriter {
    /// Creates (or truncates) this incarnation's file with zero rows written.
    pub fn create(run_dir: &Path, actor_id: u32, incarnation: u32) -> std::io::Result<Self> {
        let path = progress_path(run_dir, actor_id, incarnation);
        let err =
            |e: std::io::Error| std::io::Error::new(e.kind(), format!("{}: {e}", path.display()));
        std::fs::create_dir_all(path.parent().expect("a parent")).map_err(err)?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&path)
            .map_err(err)?;
        file.set_len(LEN as u64).map_err(err)?;
        // SAFETY: the file is this incarnation's own; nothing else writes it while it is mapped.
        let mut map = unsafe { MmapMut::map_mut(&file) }.map_err(err)?;
        map[8..16].copy_from_slice(&(incarnation as u64).to_le_bytes());
        map[16..32].fill(0);
        // The magic last: a reader never sees a half-initialised file as valid.
        map[..8].copy_from_slice(&MAGIC.to_le_bytes());
        Ok(ProgressWriter { map })
    }

    fn counter(&self, offset: usize) -> &AtomicU64 {
        // SAFETY: the map is page-aligned and LEN bytes long, so offsets 16 and 24 are aligned u64s inside
        // it; they are only ever accessed atomically.
        unsafe { &*(self.map.as_ptr().add(offset) as *const AtomicU64) }
    }

    /// Rows written into messages so far (sent or still being filled).
    pub fn set_written(&self, rows: u64) {
        self.counter(16).store(rows, Ordering::Release);
    }

    /// Rows handed to the transport so far.
    pub fn set_sent(&self, rows: u64) {
        self.counter(24).store(rows, Ordering::Release);
    }
}

/// What a progress file says.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Progress {
    pub incarnation: u32,
    pub rows_written: u64,
    pub rows_sent: u64,
}

/// Reads a progress file; `Ok(None)` when it does not exist (the incarnation died before writing a row).
pub fn read_progress(path: &Path) -> std::io::Result<Option<Progress>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(std::io::Error::new(
                e.kind(),
                format!("{}: {e}", path.display()),
            ));
        }
    };
    let word = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    if bytes.len() != LEN || word(0) != MAGIC {
        // Created but never initialised (killed inside `create`): nothing was written yet.
        return Ok(None);
    }
    Ok(Some(Progress {
        incarnation: word(8) as u32,
        rows_written: word(16),
        rows_sent: word(24),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_written_are_read_back_from_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let w = ProgressWriter::create(dir.path(), 3, 4242).unwrap();
        let path = progress_path(dir.path(), 3, 4242);
        assert_eq!(
            read_progress(&path).unwrap(),
            Some(Progress {
                incarnation: 4242,
                rows_written: 0,
                rows_sent: 0
            })
        );
        w.set_written(96);
        w.set_sent(64);
        // Read through the file, not the map: what a learner sees after the actor is gone.
        drop(w);
        let p = read_progress(&path).unwrap().unwrap();
        assert_eq!((p.rows_written, p.rows_sent), (96, 64));
        assert_eq!(read_progress(&dir.path().join("absent")).unwrap(), None);
        std::fs::write(&path, [0u8; 7]).unwrap();
        assert_eq!(
            read_progress(&path).unwrap(),
            None,
            "a torn file is no progress"
        );
    }
}
