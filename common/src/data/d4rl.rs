//! D4RL-layout HDF5 datasets (docs/methods.md): reading real D4RL files and writing our own in the same layout.
//!
//! Arrays are read as f64 whatever their stored float width (float32 in most D4RL files, float64 in
//! medium-replay); flags are accepted as HDF5 bool enums (h5py's numpy bool), integers or floats; rewards
//! and flags may be (N,) or (N, 1). Every value is checked to be finite, and a bad file is an error that
//! names the file, the key and what was expected.

use std::path::Path;

#[cfg(feature = "hdf5")]
use hdf5::types::{TypeDescriptor, VarLenUnicode};

use crate::error::DataError;

/// Returns of the complete episodes (those ended by a terminal or timeout flag), in order; a cut last
/// episode is left out.
pub fn complete_episode_returns(
    rewards: &[f64],
    terminals: &[bool],
    timeouts: &[bool],
) -> Vec<f64> {
    let mut out = vec![];
    let mut ret = 0.0;
    for ((&r, &term), &trunc) in rewards.iter().zip(terminals).zip(timeouts) {
        ret += r;
        if term || trunc {
            out.push(ret);
            ret = 0.0;
        }
    }
    out
}

/// A trajectory dataset in the D4RL layout, row-major (`observations` is len × obs_dim).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct D4rlDataset {
    pub len: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub observations: Vec<f64>,
    pub actions: Vec<f64>,
    pub rewards: Vec<f64>,
    pub terminals: Vec<bool>,
    /// All false when the file has no `timeouts` (D4RL v0).
    pub timeouts: Vec<bool>,
    pub has_timeouts: bool,
    pub next_observations: Option<Vec<f64>>,
    /// Full qpos (root x included) before each step, len × nq.
    pub qpos: Option<Vec<f64>>,
    /// Unclipped qvel before each step, len × nv.
    pub qvel: Option<Vec<f64>>,
    pub action_log_probs: Option<Vec<f64>>,
    /// Bits of the stored observation floats (32 or 64): verification tolerances depend on it.
    pub float_bits: usize,
    /// `metadata/*` string entries (ours: env, policy, seed, mujoco_version), when present.
    pub metadata: Vec<(String, String)>,
}

impl D4rlDataset {
    pub fn observation(&self, i: usize) -> &[f64] {
        &self.observations[i * self.obs_dim..(i + 1) * self.obs_dim]
    }

    pub fn action(&self, i: usize) -> &[f64] {
        &self.actions[i * self.act_dim..(i + 1) * self.act_dim]
    }

    /// Keeps the first `n` transitions.
    pub fn truncate(&mut self, n: usize) {
        if self.len <= n {
            return;
        }
        let (o, a) = (self.obs_dim, self.act_dim);
        if let (Some(q), Some(v)) = (self.qpos.as_mut(), self.qvel.as_mut()) {
            let (nq, nv) = (q.len() / self.len, v.len() / self.len);
            q.truncate(n * nq);
            v.truncate(n * nv);
        }
        self.observations.truncate(n * o);
        self.actions.truncate(n * a);
        self.rewards.truncate(n);
        self.terminals.truncate(n);
        self.timeouts.truncate(n);
        if let Some(v) = self.next_observations.as_mut() {
            v.truncate(n * o)
        }
        if let Some(v) = self.action_log_probs.as_mut() {
            v.truncate(n)
        }
        self.len = n;
    }

    /// Keeps whole episodes only: cuts after the last transition with a terminal or timeout flag.
    pub fn truncate_to_complete_episodes(&mut self) {
        let end = (0..self.len)
            .rev()
            .find(|&i| self.terminals[i] || self.timeouts[i])
            .map_or(0, |i| i + 1);
        self.truncate(end);
    }

    /// Appends `other` (same dims and optional columns). A cut last episode of `self` is closed with a
    /// timeout first, so the two never read as one episode.
    pub fn append(&mut self, mut other: D4rlDataset) {
        assert_eq!((self.obs_dim, self.act_dim), (other.obs_dim, other.act_dim));
        if self.len > 0 && !(self.terminals[self.len - 1] || self.timeouts[self.len - 1]) {
            self.timeouts[self.len - 1] = true;
            self.has_timeouts = true;
        }
        fn cat(a: &mut Option<Vec<f64>>, b: Option<Vec<f64>>) {
            match (a.as_mut(), b) {
                (Some(a), Some(b)) => a.extend(b),
                _ => *a = None,
            }
        }
        self.observations.append(&mut other.observations);
        self.actions.append(&mut other.actions);
        self.rewards.append(&mut other.rewards);
        self.terminals.append(&mut other.terminals);
        self.timeouts.append(&mut other.timeouts);
        self.has_timeouts |= other.has_timeouts;
        cat(&mut self.next_observations, other.next_observations);
        cat(&mut self.qpos, other.qpos);
        cat(&mut self.qvel, other.qvel);
        cat(&mut self.action_log_probs, other.action_log_probs);
        self.len += other.len;
    }

    /// The value of `metadata/KEY`, if the file carries it.
    pub fn metadata_value(&self, key: &str) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// Number of episodes: an episode ends where `terminals | timeouts` is set, or at the array end.
    pub fn episode_count(&self) -> usize {
        let ends = (0..self.len)
            .filter(|&i| self.terminals[i] || self.timeouts[i])
            .count();
        let tail_open =
            self.len > 0 && !(self.terminals[self.len - 1] || self.timeouts[self.len - 1]);
        ends + usize::from(tail_open)
    }

    #[cfg(feature = "hdf5")]
    /// Reads a D4RL-layout HDF5 file.
    pub fn read(path: &Path) -> Result<Self, DataError> {
        crate::input::check(path).map_err(|e| DataError::Unreadable {
            path: path.to_path_buf(),
            reason: e.reason(),
        })?;
        let file = without_file_locking()
            .open(path)
            .map_err(|e| DataError::Unreadable {
                path: path.to_path_buf(),
                reason: format!("not an HDF5 file or not readable ({e})"),
            })?;
        let r = Reader { file: &file, path };
        let (observations, n, obs_dim) = r.matrix("observations")?;
        let (actions, na, act_dim) = r.matrix("actions")?;
        r.expect_rows("actions", na, n)?;
        let rewards = r.column("rewards", n)?;
        let terminals = r.flags("terminals", n)?;
        let has_timeouts = file.link_exists("timeouts");
        let timeouts = if has_timeouts {
            r.flags("timeouts", n)?
        } else {
            vec![false; n]
        };
        let next_observations = r.optional_matrix("next_observations", n, Some(obs_dim))?;
        let qpos = r.optional_matrix("infos/qpos", n, None)?;
        let qvel = r.optional_matrix("infos/qvel", n, None)?;
        let action_log_probs = if file.link_exists("infos/action_log_probs") {
            Some(r.column("infos/action_log_probs", n)?)
        } else {
            None
        };
        let float_bits = match r
            .dataset("observations")?
            .dtype()
            .and_then(|t| t.to_descriptor())
        {
            Ok(TypeDescriptor::Float(size)) => size as usize * 8,
            _ => 64,
        };
        let mut metadata = vec![];
        if let Ok(group) = file.group("metadata") {
            for name in group.member_names().unwrap_or_default() {
                if let Ok(v) = group
                    .dataset(&name)
                    .and_then(|ds| ds.read_scalar::<VarLenUnicode>())
                {
                    metadata.push((name, v.as_str().to_string()));
                }
            }
        }
        Ok(D4rlDataset {
            len: n,
            obs_dim,
            act_dim,
            observations,
            actions,
            rewards,
            terminals,
            timeouts,
            has_timeouts,
            next_observations: next_observations.map(|(v, _)| v),
            qpos: qpos.map(|(v, _)| v),
            qvel: qvel.map(|(v, _)| v),
            action_log_probs,
            float_bits,
            metadata,
        })
    }

    /// The precision the values carry, which may be less than the storage's: a float64 file whose
    /// states and observations all round-trip through float32 holds float32 data (verification
    /// tolerances follow this, not the dtype).
    pub fn value_bits(&self) -> usize {
        if self.float_bits < 64 {
            return self.float_bits;
        }
        let f32_exact = |v: &[f64]| v.iter().all(|&x| (x as f32) as f64 == x);
        let columns = [
            Some(&self.observations),
            self.next_observations.as_ref(),
            self.qpos.as_ref(),
            self.qvel.as_ref(),
        ];
        if columns.into_iter().flatten().all(|c| f32_exact(c)) {
            32
        } else {
            64
        }
    }

    /// How many action values lie outside [-1, 1] (beyond float rounding), and the largest |a|: D4RL's
    /// actions are in [-1, 1], so any is a dataset of another convention.
    pub fn actions_outside_unit_box(&self) -> Option<(usize, f64)> {
        let outside = self.actions.iter().filter(|a| a.abs() > 1.0 + 1e-6).count();
        (outside > 0).then(|| {
            let max = self.actions.iter().fold(0f64, |m, a| m.max(a.abs()));
            (outside, max)
        })
    }

    /// Refuses a dataset whose actions leave [-1, 1], naming `path`.
    pub fn check_action_range(&self, path: &Path) -> Result<(), DataError> {
        match self.actions_outside_unit_box() {
            None => Ok(()),
            Some((n, max)) => Err(DataError::Layout {
                path: path.to_path_buf(),
                reason: format!(
                    "{n} of {} action values lie outside [-1, 1] (largest |a| {max}); D4RL-layout actions are in [-1, 1]: rescale them first",
                    self.actions.len()
                ),
            }),
        }
    }

    /// A content hash of what a preference set indexes into (observations, actions, rewards and episode
    /// flags, at the float32 precision they are stored with), as 16 hex digits.
    pub fn content_hash(&self) -> String {
        let mut h: u64 = 0x9e37_79b9_7f4a_7c15 ^ self.len as u64;
        let mut mix = |x: u64| {
            h = (h ^ x).wrapping_mul(0xff51_afd7_ed55_8ccd);
            h ^= h >> 33;
        };
        for v in [&self.observations, &self.actions, &self.rewards] {
            mix(v.len() as u64);
            for &x in v.iter() {
                mix((x as f32).to_bits() as u64);
            }
        }
        for flags in [&self.terminals, &self.timeouts] {
            for &f in flags.iter() {
                mix(f as u64);
            }
        }
        format!("{h:016x}")
    }

    /// nq and nv implied by `infos/qpos` and `infos/qvel`, when present.
    pub fn state_dims(&self) -> Option<(usize, usize)> {
        match (&self.qpos, &self.qvel) {
            (Some(q), Some(v)) if self.len > 0 => Some((q.len() / self.len, v.len() / self.len)),
            _ => None,
        }
    }

    #[cfg(feature = "hdf5")]
    /// Writes the dataset in the D4RL layout (float32 arrays, bool flags, gzip) as one atomic output
    /// (see [`crate::output`]).
    pub fn write(&self, path: &Path, existing: crate::output::Existing) -> Result<(), DataError> {
        let write_err = |reason: String| DataError::Write {
            path: path.to_path_buf(),
            reason,
        };
        if self.len == 0 {
            return Err(write_err("the dataset is empty".into()));
        }
        let out = crate::output::PendingFile::create(path, existing)?;
        self.write_to(out.path())
            .map_err(|e| write_err(e.to_string()))?;
        Ok(out.commit()?)
    }

    #[cfg(feature = "hdf5")]
    fn write_to(&self, path: &Path) -> hdf5::Result<()> {
        let file = without_file_locking().create(path)?;
        let n = self.len;
        let matrix = |g: &hdf5::Group, name: &str, data: &[f64], cols: usize| -> hdf5::Result<()> {
            let data: Vec<f32> = data.iter().map(|&x| x as f32).collect();
            let ds = g
                .new_dataset::<f32>()
                .deflate(4)
                .shape((n, cols))
                .create(name)?;
            ds.write_raw(&data[..])
        };
        let column = |g: &hdf5::Group, name: &str, data: &[f64]| -> hdf5::Result<()> {
            let data: Vec<f32> = data.iter().map(|&x| x as f32).collect();
            g.new_dataset::<f32>()
                .deflate(4)
                .shape(n)
                .create(name)?
                .write_raw(&data[..])
        };
        let flags = |name: &str, data: &[bool]| -> hdf5::Result<()> {
            file.new_dataset::<bool>()
                .deflate(4)
                .shape(n)
                .create(name)?
                .write_raw(data)
        };
        matrix(&file, "observations", &self.observations, self.obs_dim)?;
        matrix(&file, "actions", &self.actions, self.act_dim)?;
        column(&file, "rewards", &self.rewards)?;
        flags("terminals", &self.terminals)?;
        flags("timeouts", &self.timeouts)?;
        if let Some(next) = &self.next_observations {
            matrix(&file, "next_observations", next, self.obs_dim)?;
        }
        let infos = file.create_group("infos")?;
        if let (Some(q), Some(v)) = (&self.qpos, &self.qvel) {
            matrix(&infos, "qpos", q, q.len() / n)?;
            matrix(&infos, "qvel", v, v.len() / n)?;
        }
        if let Some(lp) = &self.action_log_probs {
            column(&infos, "action_log_probs", lp)?;
        }
        let meta = file.create_group("metadata")?;
        for (key, value) in &self.metadata {
            let v: VarLenUnicode = value
                .parse()
                .map_err(|e| hdf5::Error::from(format!("{e}")))?;
            meta.new_dataset::<VarLenUnicode>()
                .create(key.as_str())?
                .write_scalar(&v)?;
        }
        file.flush()
    }
}

#[cfg(feature = "hdf5")]
/// Typed, checked reads of a file's datasets by key (a path inside the file), errors naming the key.
pub(crate) struct Reader<'a> {
    file: &'a hdf5::File,
    path: &'a Path,
}

#[cfg(feature = "hdf5")]
impl<'a> Reader<'a> {
    pub(crate) fn new(file: &'a hdf5::File, path: &'a Path) -> Self {
        Reader { file, path }
    }

    pub(crate) fn path(&self) -> &Path {
        self.path
    }

    pub(crate) fn exists(&self, key: &str) -> bool {
        self.file.link_exists(key)
    }

    /// Bits of a float dataset's storage (64 when it is not a float).
    pub(crate) fn float_bits(&self, key: &str) -> usize {
        match self
            .file
            .dataset(key)
            .and_then(|d| d.dtype())
            .and_then(|t| t.to_descriptor())
        {
            Ok(TypeDescriptor::Float(size)) => size as usize * 8,
            _ => 64,
        }
    }

    fn layout(&self, reason: String) -> DataError {
        DataError::Layout {
            path: self.path.to_path_buf(),
            reason,
        }
    }

    fn dataset(&self, key: &str) -> Result<hdf5::Dataset, DataError> {
        if !self.file.link_exists(key) {
            return Err(self.layout(format!("required dataset '{key}' is missing")));
        }
        self.file
            .dataset(key)
            .map_err(|e| self.layout(format!("'{key}' is not a dataset ({e})")))
    }

    fn read_floats(&self, key: &str, ds: &hdf5::Dataset) -> Result<Vec<f64>, DataError> {
        match ds.dtype().and_then(|t| t.to_descriptor()) {
            Ok(TypeDescriptor::Float(_)) => {}
            Ok(other) => {
                return Err(self.layout(format!("'{key}' holds {other:?}, expected floats")));
            }
            Err(e) => return Err(self.layout(format!("'{key}': unreadable type ({e})"))),
        }
        let v = ds.read_raw::<f64>().map_err(|e| DataError::Unreadable {
            path: self.path.to_path_buf(),
            reason: format!("'{key}': {e}"),
        })?;
        Ok(v)
    }

    fn check_finite(&self, key: &str, v: &[f64], cols: usize) -> Result<(), DataError> {
        if let Some((i, &x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(DataError::NonFinite {
                path: self.path.to_path_buf(),
                key: key.to_string(),
                row: i / cols.max(1),
                value: x,
            });
        }
        Ok(())
    }

    fn shape_err(&self, key: &str, got: Vec<usize>, expected: String) -> DataError {
        DataError::Shape {
            path: self.path.to_path_buf(),
            key: key.to_string(),
            got,
            expected,
        }
    }

    fn expect_rows(&self, key: &str, rows: usize, n: usize) -> Result<(), DataError> {
        if rows != n {
            return Err(self.shape_err(
                key,
                vec![rows],
                format!("{n} rows, as many as 'observations'"),
            ));
        }
        Ok(())
    }

    /// A 2-D float dataset: (values, rows, cols).
    pub(crate) fn matrix(&self, key: &str) -> Result<(Vec<f64>, usize, usize), DataError> {
        let ds = self.dataset(key)?;
        let shape = ds.shape();
        if shape.len() != 2 || shape[0] == 0 || shape[1] == 0 {
            return Err(self.shape_err(key, shape, "(N, dim) with N, dim > 0".into()));
        }
        let v = self.read_floats(key, &ds)?;
        self.check_finite(key, &v, shape[1])?;
        Ok((v, shape[0], shape[1]))
    }

    fn optional_matrix(
        &self,
        key: &str,
        n: usize,
        cols: Option<usize>,
    ) -> Result<Option<(Vec<f64>, usize)>, DataError> {
        if !self.file.link_exists(key) {
            return Ok(None);
        }
        let (v, rows, c) = self.matrix(key)?;
        self.expect_rows(key, rows, n)?;
        if let Some(expected) = cols.filter(|&e| e != c) {
            return Err(self.shape_err(key, vec![rows, c], format!("({n}, {expected})")));
        }
        Ok(Some((v, c)))
    }

    /// A (N,) or (N, 1) float dataset.
    pub(crate) fn column(&self, key: &str, n: usize) -> Result<Vec<f64>, DataError> {
        let ds = self.dataset(key)?;
        self.check_column_shape(key, ds.shape(), n)?;
        let v = self.read_floats(key, &ds)?;
        self.check_finite(key, &v, 1)?;
        Ok(v)
    }

    fn check_column_shape(&self, key: &str, shape: Vec<usize>, n: usize) -> Result<(), DataError> {
        let ok = matches!(shape.as_slice(), [r] if *r == n)
            || matches!(shape.as_slice(), [r, 1] if *r == n);
        if !ok {
            return Err(self.shape_err(key, shape, format!("({n},) or ({n}, 1)")));
        }
        Ok(())
    }

    /// A (N,) or (N, 1) flag dataset: HDF5 bool enum, integer or float (non-zero is true).
    pub(crate) fn flags(&self, key: &str, n: usize) -> Result<Vec<bool>, DataError> {
        let ds = self.dataset(key)?;
        self.check_column_shape(key, ds.shape(), n)?;
        let unreadable = |e: hdf5::Error| DataError::Unreadable {
            path: self.path.to_path_buf(),
            reason: format!("'{key}': {e}"),
        };
        match ds.dtype().and_then(|t| t.to_descriptor()) {
            Ok(TypeDescriptor::Boolean) | Ok(TypeDescriptor::Enum(_)) => {
                ds.read_raw::<bool>().map_err(unreadable)
            }
            Ok(TypeDescriptor::Integer(_)) | Ok(TypeDescriptor::Unsigned(_)) => Ok(ds
                .read_raw::<i64>()
                .map_err(unreadable)?
                .into_iter()
                .map(|x| x != 0)
                .collect()),
            Ok(TypeDescriptor::Float(_)) => {
                let v = ds.read_raw::<f64>().map_err(unreadable)?;
                self.check_finite(key, &v, 1)?;
                Ok(v.into_iter().map(|x| x != 0.0).collect())
            }
            Ok(other) => Err(self.layout(format!("'{key}' holds {other:?}, expected booleans"))),
            Err(e) => Err(self.layout(format!("'{key}': unreadable type ({e})"))),
        }
    }
}

#[cfg(feature = "hdf5")]
/// HDF5's advisory `flock` is off for our files. Whole files appear only by rename (`write`), so a
/// reader never sees a half-written one and the lock guards nothing; but the lock lives on every
/// duplicate of the descriptor, and HDF5 opens without close-on-exec, so a child spawned by any
/// thread while a file is open (an actor, a test's binary) keeps the writer's exclusive lock after
/// the writer has closed it, and every reader then fails with "unable to lock file".
pub(crate) fn without_file_locking() -> hdf5::FileBuilder {
    let mut builder = hdf5::File::with_options();
    builder.with_fapl(|fapl| fapl.file_locking(false));
    builder
}
