//! TensorBoard event files, written beside `metrics.jsonl` as a run trains: the TFRecord framing (length,
//! masked CRC-32C of the length, the record, its masked CRC-32C) around `tensorflow.Event` protocol
//! buffers (`event.proto`: wall_time = 1, step = 2, file_version = 3, summary = 5, session_log = 6; a
//! `Summary.Value` is tag = 1, simple_value = 2), encoded by hand: no protobuf or TensorFlow dependency.
//! A resumed run starts a new file with a `SessionLog` START at the step it resumes from, which tells
//! TensorBoard to drop what an earlier file logged from that step on (the part of the run redone).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};

/// The prefix TensorBoard finds event files by.
pub const EVENT_FILE_PREFIX: &str = "events.out.tfevents.";

pub struct EventFile {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventFile {
    /// Starts an event file in `dir`. `resumed_at`: the step a resumed run goes on from (earlier files
    /// are kept); None removes the event files a previous attempt left there.
    pub fn create(dir: &Path, resumed_at: Option<u64>) -> Result<EventFile> {
        if resumed_at.is_none() {
            remove_event_files(dir)?;
        }
        // Unique within the process too: the pipeline resumes a run in the process that started it.
        static FILES: AtomicU64 = AtomicU64::new(0);
        let path = dir.join(format!(
            "{EVENT_FILE_PREFIX}{}.prc.{}.{}",
            wall_time() as u64,
            std::process::id(),
            FILES.fetch_add(1, Ordering::Relaxed)
        ));
        let file =
            File::create(&path).with_context(|| format!("{}: cannot create", path.display()))?;
        let mut events = EventFile {
            out: BufWriter::new(file),
            path,
        };
        let mut body = vec![];
        bytes_field(&mut body, 3, b"brain.Event:2");
        events.event(0, &body)?;
        if let Some(step) = resumed_at {
            // SessionLog { status: START (1) }.
            let mut log = vec![];
            varint_field(&mut log, 1, 1);
            let mut body = vec![];
            bytes_field(&mut body, 6, &log);
            events.event(step, &body)?;
        }
        events.flush()?;
        Ok(events)
    }

    /// Queues one scalar (written at the next [`EventFile::flush`]). Non-finite values are skipped.
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<()> {
        if !value.is_finite() {
            return Ok(());
        }
        let mut v = vec![];
        bytes_field(&mut v, 1, tag.as_bytes());
        key(&mut v, 2, 5);
        v.extend_from_slice(&(value as f32).to_le_bytes());
        let mut summary = vec![];
        bytes_field(&mut summary, 1, &v);
        let mut body = vec![];
        bytes_field(&mut body, 5, &summary);
        self.event(step, &body)
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out
            .flush()
            .with_context(|| format!("{}: write failed", self.path.display()))
    }

    /// One `Event { wall_time, step, body... }` record.
    fn event(&mut self, step: u64, body: &[u8]) -> Result<()> {
        let mut event = Vec::with_capacity(body.len() + 20);
        key(&mut event, 1, 1);
        event.extend_from_slice(&wall_time().to_le_bytes());
        varint_field(&mut event, 2, step);
        event.extend_from_slice(body);
        self.out
            .write_all(&record(&event))
            .with_context(|| format!("{}: write failed", self.path.display()))
    }
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Removes the event files in `dir` (a run started over, or an offline run rewriting its logs from its
/// checkpoint).
fn remove_event_files(dir: &Path) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(());
    };
    for entry in entries.flatten() {
        if entry
            .file_name()
            .to_string_lossy()
            .starts_with(EVENT_FILE_PREFIX)
        {
            std::fs::remove_file(entry.path())
                .with_context(|| format!("{}: cannot remove", entry.path().display()))?;
        }
    }
    Ok(())
}

/// The TFRecord framing of `data`.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82f63b78), bit by bit: event files are small.
fn crc32c(data: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in data {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0x82f6_3b78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, field: u64, wire: u64) {
    varint(out, (field << 3) | wire);
}

fn varint_field(out: &mut Vec<u8>, field: u64, v: u64) {
    key(out, field, 0);
    varint(out, v);
}

fn bytes_field(out: &mut Vec<u8>, field: u64, bytes: &[u8]) {
    key(out, field, 2);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_and_its_mask_match_the_published_check_values() {
        // The CRC-32C check value (RFC 3720, B.4) and iSCSI's 32 zero bytes.
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn a_scalar_event_is_the_protocol_buffer_tensorboard_reads() {
        let dir = tempfile::tempdir().unwrap();
        let mut f = EventFile::create(dir.path(), None).unwrap();
        f.scalar("eval/score", 300, 1.5).unwrap();
        f.scalar("eval/nan", 300, f64::NAN).unwrap();
        f.flush().unwrap();
        let bytes = std::fs::read(&f.path).unwrap();
        // Two records: the file version, the scalar (the NaN is skipped).
        let mut records = vec![];
        let mut at = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            assert_eq!(
                u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()),
                masked_crc(&bytes[at..at + 8])
            );
            let data = &bytes[at + 12..at + 12 + len];
            assert_eq!(
                u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap()),
                masked_crc(data)
            );
            records.push(data.to_vec());
            at += 16 + len;
        }
        assert_eq!(records.len(), 2);
        assert!(records[0].ends_with(b"\x1a\x0dbrain.Event:2"));
        // wall_time (9 bytes), step 300 = varint ac 02, summary { value { tag, simple_value } }.
        let scalar = &records[1][9..];
        let mut want = vec![0x10, 0xac, 0x02, 0x2a, 19, 0x0a, 17, 0x0a, 10];
        want.extend_from_slice(b"eval/score");
        want.push(0x15);
        want.extend_from_slice(&1.5f32.to_le_bytes());
        assert_eq!(scalar, &want[..]);
        // A fresh start removes an earlier attempt's file; a resumed one keeps it.
        let files = || std::fs::read_dir(dir.path()).unwrap().count();
        EventFile::create(dir.path(), Some(300)).unwrap();
        assert_eq!(files(), 2);
        EventFile::create(dir.path(), None).unwrap();
        assert_eq!(files(), 1);
    }
}
