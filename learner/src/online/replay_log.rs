//! The SAC replay buffer's part of a checkpoint: an append-only file of rows,
//! `checkpoints/replay-GEN.rows` (a 32-byte header, then rows of the wire's layout as little-endian f32).
//!
//! Each checkpoint appends only the rows inserted since the previous one (a few MB, not the whole buffer),
//! syncs the file, and only then renames the new checkpoint into place; the checkpoint records how many rows
//! of the file it covers. A crash mid-append therefore leaves a tail that no checkpoint covers, cut off on
//! resume. The newest `len` covered rows are, in insertion order, exactly what the buffer held, so a resumed
//! buffer is slot for slot the one that was checkpointed. When the file would pass twice the buffer's
//! capacity, the buffer is written to the next generation instead; the old one is removed once a checkpoint
//! names the new one.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use prc_common::nets::file::TensorFile;

use crate::online::replay::ReplayBuffer;
use crate::run::checkpoint::numbers;

const MAGIC: &[u8; 8] = b"PRCRPLY1";
const HEADER: u64 = 32;

/// What a checkpoint records about the replay log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReplayMark {
    pub generation: u64,
    /// Rows of the file this checkpoint covers.
    pub file_rows: u64,
    /// The buffer's fill, next slot and rows ever inserted at the checkpoint.
    pub len: u64,
    pub next: u64,
    pub inserted: u64,
}

impl ReplayMark {
    /// The checkpoint metadata key it is written under.
    const KEY: &'static str = "prc.replay";

    /// Records the mark in a checkpoint's metadata.
    pub fn write(&self, file: &mut TensorFile) {
        let v = [
            self.generation,
            self.file_rows,
            self.len,
            self.next,
            self.inserted,
        ];
        file.metadata
            .insert(Self::KEY.into(), v.map(|x| x.to_string()).join(","));
    }

    /// The mark a checkpoint (read from `path`) records; None for a checkpoint of an earlier prc,
    /// which had no replay log.
    pub fn read(file: &TensorFile, path: &Path) -> Result<Option<ReplayMark>> {
        if !file.metadata.contains_key(Self::KEY) {
            return Ok(None);
        }
        let x: Vec<u64> = numbers(file, path, Self::KEY)?;
        let [generation, file_rows, len, next, inserted] = x[..] else {
            bail!(
                "{}: metadata {} is not 5 numbers",
                path.display(),
                Self::KEY
            );
        };
        Ok(Some(ReplayMark {
            generation,
            file_rows,
            len,
            next,
            inserted,
        }))
    }
}

pub fn log_path(dir: &Path, generation: u64) -> PathBuf {
    dir.join(format!("replay-{generation}.rows"))
}

pub struct ReplayLog {
    dir: PathBuf,
    stride: usize,
    generation: u64,
    file: File,
    file_rows: u64,
    /// The buffer's `inserted()` when the file last caught up with it.
    logged_inserted: u64,
    /// A generation the next committed checkpoint makes obsolete.
    obsolete: Option<u64>,
}

fn header(stride: usize) -> [u8; HEADER as usize] {
    let mut h = [0u8; HEADER as usize];
    h[..8].copy_from_slice(MAGIC);
    h[8..12].copy_from_slice(&(stride as u32).to_le_bytes());
    h
}

fn as_bytes(rows: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding and any byte pattern is a valid u8; the file format is little-endian,
    // which is every host this builds for (checked at compile time below).
    unsafe { std::slice::from_raw_parts(rows.as_ptr() as *const u8, std::mem::size_of_val(rows)) }
}
const _: () = assert!(cfg!(target_endian = "little"));

impl ReplayLog {
    fn create_generation(dir: &Path, generation: u64, stride: usize) -> Result<File> {
        let path = log_path(dir, generation);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&path)
            .with_context(|| format!("{}: cannot create", path.display()))?;
        file.write_all(&header(stride))
            .with_context(|| format!("{}: cannot write", path.display()))?;
        Ok(file)
    }

    /// A new run's log (generation 0, empty).
    pub fn create(dir: &Path, stride: usize) -> Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
        let file = Self::create_generation(dir, 0, stride)?;
        Ok(ReplayLog {
            dir: dir.to_path_buf(),
            stride,
            generation: 0,
            file,
            file_rows: 0,
            logged_inserted: 0,
            obsolete: None,
        })
    }

    /// Appends what the buffer gained since the last call (or starts the next generation with all of it)
    /// and syncs; returns what the checkpoint about to be written must record. Call [`Self::committed`]
    /// once that checkpoint is in place.
    pub fn append(&mut self, replay: &ReplayBuffer) -> Result<ReplayMark> {
        let new = replay.inserted() - self.logged_inserted;
        let len = replay.len() as u64;
        let compact = self.file_rows + new.min(len) > 2 * replay.capacity() as u64;
        // More new rows than the buffer holds: only its content is still there to write, and the rows
        // before it in the file no longer join on; that is fine, only the newest `len` are ever read.
        let take = if compact { len } else { new.min(len) };
        if compact {
            self.obsolete = Some(self.generation);
            self.generation += 1;
            self.file = Self::create_generation(&self.dir, self.generation, self.stride)?;
            self.file_rows = 0;
        }
        let path = log_path(&self.dir, self.generation);
        self.file
            .seek(SeekFrom::Start(
                HEADER + self.file_rows * (self.stride as u64 * 4),
            ))
            .with_context(|| format!("{}: seek", path.display()))?;
        for part in replay.newest_rows(take as usize) {
            self.file
                .write_all(as_bytes(part))
                .with_context(|| format!("{}: cannot append replay rows", path.display()))?;
        }
        self.file
            .sync_data()
            .with_context(|| format!("{}: cannot sync", path.display()))?;
        self.file_rows += take;
        self.logged_inserted = replay.inserted();
        Ok(ReplayMark {
            generation: self.generation,
            file_rows: self.file_rows,
            len,
            next: replay.next_slot() as u64,
            inserted: replay.inserted(),
        })
    }

    /// The checkpoint naming the newest mark is in place: an older generation can go.
    pub fn committed(&mut self) {
        if let Some(g) = self.obsolete.take() {
            let _ = std::fs::remove_file(log_path(&self.dir, g));
        }
    }

    /// Reopens the log a checkpoint names, refills `replay` (empty) from it and cuts off any rows no
    /// checkpoint covers. Missing, short or foreign files are errors naming them.
    pub fn resume(dir: &Path, mark: ReplayMark, replay: &mut ReplayBuffer) -> Result<Self> {
        let stride = replay.layout().stride();
        let path = log_path(dir, mark.generation);
        let mut file = open_covering(&path, stride, mark, replay.capacity())?;
        let rows = read_newest(&mut file, &path, stride, mark)?;
        replay.restore(&rows, mark.next as usize, mark.inserted);
        remove_other_generations(dir, &path);
        Ok(ReplayLog {
            dir: dir.to_path_buf(),
            stride,
            generation: mark.generation,
            file,
            file_rows: mark.file_rows,
            logged_inserted: mark.inserted,
            obsolete: None,
        })
    }
}

/// Opens the log at `path` for `mark`: a log of rows of `stride` floats holding at least the rows the
/// checkpoint covers, whose fill and next slot fit a buffer of `capacity`; rows after the covered ones
/// (appended for a checkpoint that never landed) are cut off.
fn open_covering(path: &Path, stride: usize, mark: ReplayMark, capacity: usize) -> Result<File> {
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| {
            format!(
                "{}: cannot open the replay rows the checkpoint names",
                path.display()
            )
        })?;
    let mut h = [0u8; HEADER as usize];
    file.read_exact(&mut h)
        .with_context(|| format!("{}: no replay-log header", path.display()))?;
    if h != header(stride) {
        bail!(
            "{}: not a replay log of rows of {stride} floats (another env or a corrupt file)",
            path.display()
        );
    }
    let need = HEADER + mark.file_rows * stride as u64 * 4;
    let have = file
        .metadata()
        .with_context(|| format!("{}: stat", path.display()))?
        .len();
    if have < need {
        bail!(
            "{}: truncated: {have} bytes, the checkpoint covers {} rows ({need} bytes)",
            path.display(),
            mark.file_rows
        );
    }
    if mark.len > mark.file_rows || mark.len > capacity as u64 || mark.next >= capacity as u64 {
        bail!(
            "{}: the checkpoint's replay fill {} / next slot {} do not fit {} logged rows and capacity {}",
            path.display(),
            mark.len,
            mark.next,
            mark.file_rows,
            capacity
        );
    }
    file.set_len(need)
        .with_context(|| format!("{}: cannot cut off uncovered rows", path.display()))?;
    Ok(file)
}

/// The newest `mark.len` covered rows of the log, in insertion order; NaN or infinities are an error.
fn read_newest(file: &mut File, path: &Path, stride: usize, mark: ReplayMark) -> Result<Vec<f32>> {
    let row_bytes = stride as u64 * 4;
    let end = HEADER + mark.file_rows * row_bytes;
    file.seek(SeekFrom::Start(end - mark.len * row_bytes))?;
    let mut rows = vec![0f32; mark.len as usize * stride];
    // SAFETY: reading bytes into f32 storage; every byte pattern is a valid f32.
    let buf =
        unsafe { std::slice::from_raw_parts_mut(rows.as_mut_ptr() as *mut u8, rows.len() * 4) };
    file.read_exact(buf)
        .with_context(|| format!("{}: cannot read replay rows", path.display()))?;
    if rows.iter().any(|v| !v.is_finite()) {
        bail!(
            "{}: replay rows hold NaN or infinite values (corrupt)",
            path.display()
        );
    }
    Ok(rows)
}

/// Removes the logs in `dir` other than `keep`: leftovers of a compaction that never got its checkpoint.
fn remove_other_generations(dir: &Path, keep: &Path) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if name.starts_with("replay-") && name.ends_with(".rows") && e.path() != keep {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prc_common::wire::RowLayout;

    fn rows(range: std::ops::Range<usize>, stride: usize) -> Vec<f32> {
        range.flat_map(|i| vec![i as f32; stride]).collect()
    }

    fn slots(r: &ReplayBuffer) -> Vec<f32> {
        let [a, b] = r.newest_rows(r.len());
        a.iter()
            .chain(b)
            .step_by(r.layout().stride())
            .copied()
            .collect()
    }

    #[test]
    fn appends_resume_the_same_buffer_and_an_uncovered_tail_is_cut_off() {
        let dir = tempfile::tempdir().unwrap();
        let layout = RowLayout::new(1, 1);
        let stride = layout.stride();
        let mut rb = ReplayBuffer::new(layout, 10);
        let mut log = ReplayLog::create(dir.path(), stride).unwrap();
        rb.insert(&rows(0..6, stride), 6);
        let m1 = log.append(&rb).unwrap();
        assert_eq!((m1.file_rows, m1.len, m1.inserted), (6, 6, 6));
        rb.insert(&rows(6..13, stride), 7);
        let m2 = log.append(&rb).unwrap();
        // Only the 7 new rows were appended.
        assert_eq!((m2.file_rows, m2.len, m2.next), (13, 10, 3));
        // Rows appended for a checkpoint that never landed.
        rb.insert(&rows(13..15, stride), 2);
        log.append(&rb).unwrap();

        let mut back = ReplayBuffer::new(layout, 10);
        let mut log2 = ReplayLog::resume(dir.path(), m2, &mut back).unwrap();
        assert_eq!(slots(&back), (3..13).map(|i| i as f32).collect::<Vec<_>>());
        assert_eq!((back.next_slot(), back.inserted()), (3, 13));
        let len = std::fs::metadata(log_path(dir.path(), 0)).unwrap().len();
        assert_eq!(
            len,
            HEADER + 13 * stride as u64 * 4,
            "the uncovered tail is gone"
        );
        // Appending after the resume continues the file.
        back.insert(&rows(100..101, stride), 1);
        assert_eq!(log2.append(&back).unwrap().file_rows, 14);
    }

    #[test]
    fn a_long_run_compacts_into_a_new_generation() {
        let dir = tempfile::tempdir().unwrap();
        let layout = RowLayout::new(1, 1);
        let stride = layout.stride();
        let mut rb = ReplayBuffer::new(layout, 4);
        let mut log = ReplayLog::create(dir.path(), stride).unwrap();
        let mut mark = None;
        for k in 0..5 {
            rb.insert(&rows(3 * k..3 * k + 3, stride), 3);
            mark = Some(log.append(&rb).unwrap());
            log.committed();
        }
        let mark = mark.unwrap();
        assert!(mark.generation >= 1, "{mark:?}");
        assert!(mark.file_rows <= 8);
        assert!(
            !log_path(dir.path(), 0).exists(),
            "the old generation is removed"
        );
        let mut back = ReplayBuffer::new(layout, 4);
        ReplayLog::resume(dir.path(), mark, &mut back).unwrap();
        assert_eq!(slots(&back), slots(&rb));
        assert_eq!(slots(&back), vec![11.0, 12.0, 13.0, 14.0]);
    }

    #[test]
    fn a_short_or_foreign_log_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let layout = RowLayout::new(1, 1);
        let mut rb = ReplayBuffer::new(layout, 10);
        let mut log = ReplayLog::create(dir.path(), layout.stride()).unwrap();
        rb.insert(&rows(0..6, layout.stride()), 6);
        let m = log.append(&rb).unwrap();
        let path = log_path(dir.path(), 0);
        let full = std::fs::read(&path).unwrap();
        std::fs::write(&path, &full[..full.len() - 4]).unwrap();
        let err = ReplayLog::resume(dir.path(), m, &mut ReplayBuffer::new(layout, 10))
            .err()
            .unwrap();
        assert!(
            format!("{err:#}").contains("replay-0.rows")
                && format!("{err:#}").contains("truncated")
        );
        std::fs::write(&path, &full).unwrap();
        let other = RowLayout::new(2, 1);
        let err = ReplayLog::resume(dir.path(), m, &mut ReplayBuffer::new(other, 10))
            .err()
            .unwrap();
        assert!(format!("{err:#}").contains("not a replay log"), "{err:#}");
    }
}
