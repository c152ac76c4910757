//! The native trajectory-dataset file (`.prcd`): an rkyv archive that is memory-mapped and read in place.
//!
//! Layout: a 64-byte header, then the archive of [`TrajectoryFile`].
//!
//! ```text
//! 0   8  magic  b"PRCDATA\0"
//! 8   4  format version (u32 LE)
//! 12  4  reserved (0)
//! 16  8  archive length in bytes (u64 LE)
//! 24  8  checksum of the archive bytes (u64 LE)
//! 32 32  reserved (0)
//! 64     archive
//! ```
//!
//! Opening checks, in order: the magic and version, the length against the file size (a truncated copy is
//! caught here), the checksum (flipped bits), rkyv's structural validation, the array lengths against
//! `len × dim`, and that every float is finite. Only then are slices handed out, straight from the mapping.

use crate::output::Existing;
use std::path::{Path, PathBuf};

use rkyv::rend::f64_le;

use crate::data::D4rlDataset;
use crate::error::DataError;

pub const MAGIC: &[u8; 8] = b"PRCDATA\0";
pub const FORMAT_VERSION: u32 = 1;
const HEADER: usize = 64;

/// What a `.prcd` file archives. Floats are f64 so an import from a float64 HDF5 file loses nothing;
/// `float_bits` records the precision the data came with (verification tolerances depend on it).
#[derive(Debug, rkyv::Archive, rkyv::Serialize, rkyv::Deserialize)]
pub struct TrajectoryFile {
    pub len: u64,
    pub obs_dim: u32,
    pub act_dim: u32,
    pub float_bits: u32,
    pub has_timeouts: bool,
    pub observations: Vec<f64>,
    pub actions: Vec<f64>,
    pub rewards: Vec<f64>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    pub next_observations: Option<Vec<f64>>,
    pub qpos: Option<Vec<f64>>,
    pub qvel: Option<Vec<f64>>,
    pub action_log_probs: Option<Vec<f64>>,
    pub metadata: Vec<(String, String)>,
}

/// 64-bit FNV-1a over 8-byte words (then the tail): fast enough to check hundreds of MB on open.
pub fn checksum(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        h ^= u64::from_le_bytes(c.try_into().unwrap());
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
        h ^= h >> 29;
    }
    for &b in chunks.remainder() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Is this file a native dataset (by its first bytes)?
pub fn is_native(path: &Path) -> bool {
    use std::io::Read;
    let mut magic = [0u8; 8];
    crate::input::open(path)
        .map_err(std::io::Error::other)
        .and_then(|mut f| f.read_exact(&mut magic))
        .map(|_| &magic == MAGIC)
        .unwrap_or(false)
}

/// Writes `data` as a native file, atomically (a temp file renamed into place: a crash mid-write leaves
/// no file that looks whole).
pub fn write(data: &D4rlDataset, path: &Path, existing: Existing) -> Result<(), DataError> {
    let file = TrajectoryFile {
        len: data.len as u64,
        obs_dim: data.obs_dim as u32,
        act_dim: data.act_dim as u32,
        float_bits: data.float_bits as u32,
        has_timeouts: data.has_timeouts,
        observations: data.observations.clone(),
        actions: data.actions.clone(),
        rewards: data.rewards.clone(),
        terminals: data.terminals.clone(),
        timeouts: data.timeouts.clone(),
        next_observations: data.next_observations.clone(),
        qpos: data.qpos.clone(),
        qvel: data.qvel.clone(),
        action_log_probs: data.action_log_probs.clone(),
        metadata: data.metadata.clone(),
    };
    let archive = rkyv::to_bytes::<rkyv::rancor::Error>(&file).map_err(|e| DataError::Write {
        path: path.to_path_buf(),
        reason: format!("archive: {e}"),
    })?;
    let mut bytes = Vec::with_capacity(HEADER + archive.len());
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    bytes.extend_from_slice(&0u32.to_le_bytes());
    bytes.extend_from_slice(&(archive.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&checksum(&archive).to_le_bytes());
    bytes.resize(HEADER, 0);
    bytes.extend_from_slice(&archive);
    Ok(crate::output::write_file(path, existing, &bytes)?)
}

/// An open native dataset: the mapping, validated, with slices read in place.
pub struct NativeDataset {
    path: PathBuf,
    map: memmap2::Mmap,
}

impl NativeDataset {
    pub fn open(path: &Path) -> Result<Self, DataError> {
        let corrupt = |reason: String| DataError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let file = crate::input::open(path).map_err(|e| DataError::Unreadable {
            path: path.to_path_buf(),
            reason: e.reason(),
        })?;
        // SAFETY: the file is opened read-only and everything read from the mapping is validated below;
        // a file changed underneath a running process is outside what this reader defends against.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DataError::Unreadable {
            path: path.to_path_buf(),
            reason: format!("mmap: {e}"),
        })?;
        if map.len() < HEADER || &map[..8] != MAGIC {
            return Err(DataError::Layout {
                path: path.to_path_buf(),
                reason: "not a native prc dataset (no PRCDATA header)".into(),
            });
        }
        let version = u32::from_le_bytes(map[8..12].try_into().unwrap());
        if version != FORMAT_VERSION {
            return Err(corrupt(format!(
                "format version {version}, this build reads version {FORMAT_VERSION}"
            )));
        }
        let archive_len = u64::from_le_bytes(map[16..24].try_into().unwrap());
        let stored_sum = u64::from_le_bytes(map[24..32].try_into().unwrap());
        let have = (map.len() - HEADER) as u64;
        if archive_len != have {
            return Err(corrupt(format!(
                "header promises {archive_len} archive bytes, the file has {have} (truncated or appended to)"
            )));
        }
        if checksum(&map[HEADER..]) != stored_sum {
            return Err(corrupt(
                "checksum mismatch: the archive bytes were changed after writing".into(),
            ));
        }
        let data = NativeDataset {
            path: path.to_path_buf(),
            map,
        };
        rkyv::access::<ArchivedTrajectoryFile, rkyv::rancor::Error>(data.archive_bytes())
            .map_err(|e| corrupt(format!("archive does not validate: {e}")))?;
        data.check_shapes()?;
        Ok(data)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The whole mapped file (every slice this type hands out lies inside it).
    pub fn mapped_bytes(&self) -> &[u8] {
        &self.map
    }

    fn archive_bytes(&self) -> &[u8] {
        &self.map[HEADER..]
    }

    fn archived(&self) -> &ArchivedTrajectoryFile {
        // SAFETY: validated with `rkyv::access` in `open`, and the mapping is immutable.
        unsafe { rkyv::access_unchecked::<ArchivedTrajectoryFile>(self.archive_bytes()) }
    }

    pub fn len(&self) -> usize {
        self.archived().len.to_native() as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn obs_dim(&self) -> usize {
        self.archived().obs_dim.to_native() as usize
    }

    pub fn act_dim(&self) -> usize {
        self.archived().act_dim.to_native() as usize
    }

    pub fn observations(&self) -> &[f64] {
        floats(&self.archived().observations)
    }

    pub fn actions(&self) -> &[f64] {
        floats(&self.archived().actions)
    }

    pub fn rewards(&self) -> &[f64] {
        floats(&self.archived().rewards)
    }

    pub fn terminals(&self) -> &[bool] {
        self.archived().terminals.as_slice()
    }

    pub fn timeouts(&self) -> &[bool] {
        self.archived().timeouts.as_slice()
    }

    pub fn float_bits(&self) -> usize {
        self.archived().float_bits.to_native() as usize
    }

    pub fn has_next_observations(&self) -> bool {
        self.archived().next_observations.is_some()
    }

    pub fn has_states(&self) -> bool {
        self.archived().qpos.is_some() && self.archived().qvel.is_some()
    }

    /// The `metadata/*` entries, copied (they are a handful of short strings).
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        self.archived()
            .metadata
            .iter()
            .map(|e| (e.0.to_string(), e.1.to_string()))
            .collect()
    }

    pub fn metadata_value(&self, key: &str) -> Option<&str> {
        self.archived()
            .metadata
            .iter()
            .find(|e| e.0.as_str() == key)
            .map(|e| e.1.as_str())
    }

    fn optional(
        v: &rkyv::option::ArchivedOption<rkyv::vec::ArchivedVec<f64_le>>,
    ) -> Option<&[f64]> {
        v.as_ref().map(floats)
    }

    fn check_shapes(&self) -> Result<(), DataError> {
        let a = self.archived();
        let n = self.len();
        let (o, d) = (self.obs_dim(), self.act_dim());
        let shape = |key: &str, got: usize, per_row: usize| -> Result<(), DataError> {
            if got != n * per_row {
                return Err(DataError::Shape {
                    path: self.path.clone(),
                    key: key.into(),
                    got: vec![got],
                    expected: format!("{n} × {per_row} values"),
                });
            }
            Ok(())
        };
        shape("observations", a.observations.len(), o)?;
        shape("actions", a.actions.len(), d)?;
        shape("rewards", a.rewards.len(), 1)?;
        shape("terminals", a.terminals.len(), 1)?;
        shape("timeouts", a.timeouts.len(), 1)?;
        if let Some(v) = Self::optional(&a.next_observations) {
            shape("next_observations", v.len(), o)?;
        }
        if let Some(v) = Self::optional(&a.action_log_probs) {
            shape("infos/action_log_probs", v.len(), 1)?;
        }
        for (key, v) in [("infos/qpos", &a.qpos), ("infos/qvel", &a.qvel)] {
            if let Some(v) = Self::optional(v)
                && n > 0
                && v.len() % n != 0
            {
                return Err(DataError::Shape {
                    path: self.path.clone(),
                    key: key.into(),
                    got: vec![v.len()],
                    expected: format!("a multiple of {n} values (one state per row)"),
                });
            }
        }
        let finite = |key: &str, v: &[f64], per_row: usize| -> Result<(), DataError> {
            match v.iter().position(|x| !x.is_finite()) {
                Some(i) => Err(DataError::NonFinite {
                    path: self.path.clone(),
                    key: key.into(),
                    row: i / per_row.max(1),
                    value: v[i],
                }),
                None => Ok(()),
            }
        };
        finite("observations", self.observations(), o)?;
        finite("actions", self.actions(), d)?;
        finite("rewards", self.rewards(), 1)?;
        if let Some(v) = Self::optional(&a.next_observations) {
            finite("next_observations", v, o)?;
        }
        Ok(())
    }

    /// An owned copy in the in-memory layout (for HDF5 export and for training, which copies into
    /// tensors anyway).
    pub fn to_dataset(&self) -> D4rlDataset {
        let a = self.archived();
        D4rlDataset {
            len: self.len(),
            obs_dim: self.obs_dim(),
            act_dim: self.act_dim(),
            observations: self.observations().to_vec(),
            actions: self.actions().to_vec(),
            rewards: self.rewards().to_vec(),
            terminals: self.terminals().to_vec(),
            timeouts: self.timeouts().to_vec(),
            has_timeouts: a.has_timeouts,
            next_observations: Self::optional(&a.next_observations).map(<[f64]>::to_vec),
            qpos: Self::optional(&a.qpos).map(<[f64]>::to_vec),
            qvel: Self::optional(&a.qvel).map(<[f64]>::to_vec),
            action_log_probs: Self::optional(&a.action_log_probs).map(<[f64]>::to_vec),
            float_bits: a.float_bits.to_native() as usize,
            metadata: a
                .metadata
                .iter()
                .map(|e| (e.0.to_string(), e.1.to_string()))
                .collect(),
        }
    }
}

/// The archived floats as `&[f64]`, in place.
fn floats(v: &rkyv::vec::ArchivedVec<f64_le>) -> &[f64] {
    let s: &[f64_le] = v.as_slice();
    #[cfg(not(target_endian = "little"))]
    compile_error!("the native dataset reader maps little-endian floats in place");
    // SAFETY: on a little-endian target `f64_le` is a transparent wrapper of an f64 with its alignment,
    // and rkyv validated the slice's bounds and alignment in `open`.
    unsafe { std::slice::from_raw_parts(s.as_ptr().cast::<f64>(), s.len()) }
}

/// Reads a dataset in any format: native (by its magic), D4RL-layout HDF5, or a Minari directory.
pub fn read_any(path: &Path) -> Result<D4rlDataset, DataError> {
    if path.is_dir() {
        #[cfg(feature = "hdf5")]
        if super::minari::is_minari(path) {
            return super::minari::read(path);
        }
        return Err(DataError::Unreadable {
            path: path.to_path_buf(),
            reason: "is a directory but not a Minari dataset (no data/main_data.hdf5); expected a native .prcd file, D4RL-layout HDF5 or a Minari dataset directory"
                .into(),
        });
    }
    // Not a directory: a regular file, or refused before any reader opens it (a fifo would block).
    crate::input::check(path).map_err(|e| DataError::Unreadable {
        path: path.to_path_buf(),
        reason: e.reason(),
    })?;
    if is_native(path) {
        return Ok(NativeDataset::open(path)?.to_dataset());
    }
    #[cfg(feature = "hdf5")]
    return D4rlDataset::read(path);
    #[cfg(not(feature = "hdf5"))]
    Err(DataError::Unreadable {
        path: path.to_path_buf(),
        reason: "not a native dataset, and this build of prc-common reads no HDF5 (feature `hdf5`)"
            .into(),
    })
}
