//! Minari datasets (the maintained successor of D4RL, recorded in Gymnasium's v5 envs): a directory
//! with `data/main_data.hdf5`, one `episode_N` group per episode, and `data/metadata.json`.
//!
//! The layout, as the `minari` package's HDF5 storage writes it (`minari/dataset/_storages/hdf5_storage.py`
//! and `minari_storage.py`): each episode group holds `observations` (T + 1 rows: the reset observation,
//! then the one after every step), `actions`, `rewards`, `terminations` and `truncations` (T rows each) and
//! an `infos` group; `metadata.json` holds the env spec (`env_spec`, Gymnasium's `EnvSpec.to_json()`, a
//! JSON string) among the dataset's totals. Episodes are read in the order of their numbers and laid out
//! as one D4RL-layout dataset: observations the first T rows, `next_observations` the last T,
//! `terminals` the terminations, `timeouts` the truncations.
//!
//! States: `infos/qpos` and `infos/qvel` are used when recorded, with T + 1 rows (the reset info, then
//! every step's: Minari's collector records infos so) or T rows (the state before each step, as this
//! module writes them); without them `dataset verify` says the file records no states.

use std::path::{Path, PathBuf};

#[cfg(feature = "hdf5")]
use serde_json::Value;

#[cfg(feature = "hdf5")]
use super::d4rl::{D4rlDataset, Reader, without_file_locking};
use crate::env::{EnvId, Task, Variant};
#[cfg(feature = "hdf5")]
use crate::error::DataError;
#[cfg(feature = "hdf5")]
use crate::output::{Existing, PendingDir};

const MAIN_FILE: &str = "main_data.hdf5";
#[cfg(feature = "hdf5")]
const METADATA_FILE: &str = "metadata.json";

/// The `data/` directory of a Minari dataset at `path` (the dataset's directory or its `data/`).
fn data_dir(path: &Path) -> Option<PathBuf> {
    [path.join("data"), path.to_path_buf()]
        .into_iter()
        .find(|d| d.join(MAIN_FILE).is_file())
}

/// Whether `path` is a Minari dataset directory.
pub fn is_minari(path: &Path) -> bool {
    path.is_dir() && data_dir(path).is_some()
}

/// Gymnasium's id of one of our v5 envs (`hopper-v5` → `Hopper-v5`); `None` for the D4RL variants,
/// which Minari does not have.
pub fn gymnasium_id(env: EnvId) -> Option<String> {
    if env.variant != Variant::V5 {
        return None;
    }
    let task = match env.task {
        Task::Hopper => "Hopper",
        Task::Walker2d => "Walker2d",
        Task::HalfCheetah => "HalfCheetah",
    };
    Some(format!("{task}-v5"))
}

/// Our env for a Minari env id (`Hopper-v5` → `hopper-v5`): only the v5 ids of the three tasks.
pub fn env_for_gymnasium_id(id: &str) -> Result<EnvId, String> {
    let expected =
        "expected Hopper-v5, Walker2d-v5 or HalfCheetah-v5 (the Gymnasium envs reproduced here)";
    match id.parse::<EnvId>() {
        Ok(env) if env.variant == Variant::V5 && id.to_ascii_lowercase().ends_with("-v5") => {
            Ok(env)
        }
        _ => Err(format!("env id '{id}': {expected}")),
    }
}

#[cfg(feature = "hdf5")]
fn layout(path: &Path, reason: String) -> DataError {
    DataError::Minari {
        path: path.to_path_buf(),
        reason,
    }
}

#[cfg(feature = "hdf5")]
/// The env id in `metadata.json`'s `env_spec` (a JSON string, or an object).
fn env_id_of(meta: &Value, path: &Path) -> Result<String, DataError> {
    let spec = meta
        .get("env_spec")
        .ok_or_else(|| layout(path, "metadata.json has no env_spec".into()))?;
    let spec: Value = match spec {
        Value::String(s) => serde_json::from_str(s)
            .map_err(|e| layout(path, format!("metadata.json: env_spec is not JSON ({e})")))?,
        other => other.clone(),
    };
    spec.get("id")
        .and_then(Value::as_str)
        .map(str::to_string)
        .ok_or_else(|| layout(path, "metadata.json: env_spec has no id".into()))
}

#[cfg(feature = "hdf5")]
/// Reads a Minari dataset directory as one D4RL-layout dataset (metadata `env` is our env name).
pub fn read(path: &Path) -> Result<D4rlDataset, DataError> {
    let dir = data_dir(path).ok_or_else(|| {
        layout(
            path,
            format!("expected data/{MAIN_FILE} (a Minari dataset directory)"),
        )
    })?;
    let meta_path = dir.join(METADATA_FILE);
    let meta: Value = crate::input::read_to_string(&meta_path)
        .map_err(|e| layout(&meta_path, format!("cannot read ({})", e.reason())))
        .and_then(|s| {
            serde_json::from_str(&s).map_err(|e| layout(&meta_path, format!("not JSON ({e})")))
        })?;
    let env_id = env_id_of(&meta, &meta_path)?;
    let env = env_for_gymnasium_id(&env_id).map_err(|reason| layout(&meta_path, reason))?;

    let main = dir.join(MAIN_FILE);
    crate::input::check(&main).map_err(|e| DataError::Unreadable {
        path: main.clone(),
        reason: e.reason(),
    })?;
    let file = without_file_locking()
        .open(&main)
        .map_err(|e| DataError::Unreadable {
            path: main.clone(),
            reason: format!("not an HDF5 file or not readable ({e})"),
        })?;
    let numbered = episode_groups(&file, &main)?;
    let r = Reader::new(&file, &main);
    let mut out = D4rlDataset {
        has_timeouts: true,
        next_observations: Some(vec![]),
        float_bits: 32,
        ..Default::default()
    };
    let mut states: Option<States> = Some((vec![], vec![]));
    for (k, (_, name)) in numbered.iter().enumerate() {
        let t = append_episode(&r, name, &mut out)?;
        // Each group is one episode, however its last step is flagged: one that neither terminated nor
        // was truncated (a recording cut short) ends as a truncation when another episode follows, so
        // that no clip or transition runs on into it. The last group's end is the data's; left open, it
        // stays an episode cut short (as a native file's last one is).
        let last = out.len - 1;
        if k + 1 < numbered.len() && !out.terminals[last] && !out.timeouts[last] {
            out.timeouts[last] = true;
        }
        states = match (states, episode_states(&r, name, t)?) {
            (Some((mut q, mut v)), Some((eq, ev))) => {
                q.extend(eq);
                v.extend(ev);
                Some((q, v))
            }
            _ => None,
        };
    }
    if let Some((q, v)) = states {
        out.qpos = Some(q);
        out.qvel = Some(v);
    }
    out.metadata = vec![
        ("env".into(), env.to_string()),
        ("source".into(), format!("minari {}", path.display())),
        ("minari_env_id".into(), env_id),
    ];
    if let Some(id) = meta.get("dataset_id").and_then(Value::as_str) {
        out.metadata
            .push(("minari_dataset_id".into(), id.to_string()));
    }
    Ok(out)
}

#[cfg(feature = "hdf5")]
/// The file's `episode_N` groups in episode order, each number once.
fn episode_groups(file: &hdf5::File, main: &Path) -> Result<Vec<(u64, String)>, DataError> {
    let mut numbered: Vec<(u64, String)> = file
        .member_names()
        .map_err(|e| layout(main, format!("cannot list episodes ({e})")))?
        .into_iter()
        .filter_map(|name| {
            let n = name.strip_prefix("episode_")?.parse().ok()?;
            Some((n, name))
        })
        .collect();
    numbered.sort();
    if numbered.is_empty() {
        return Err(layout(main, "no episode_N groups".into()));
    }
    // Minari names episodes episode_0, episode_1, ...: another spelling of a number (episode_00 beside
    // episode_0) would read one episode twice.
    if let Some((n, name)) = numbered
        .iter()
        .find(|(n, name)| *name != format!("episode_{n}"))
    {
        return Err(layout(
            main,
            format!("group '{name}': expected the name episode_{n} (no leading zeros)"),
        ));
    }
    Ok(numbered)
}

#[cfg(feature = "hdf5")]
/// Appends episode group `name`'s steps to `out` (observations, next observations, actions, rewards and
/// flags); returns its step count T.
fn append_episode(r: &Reader, name: &str, out: &mut D4rlDataset) -> Result<usize, DataError> {
    let key = |k: &str| format!("{name}/{k}");
    let (obs, rows, obs_dim) = r.matrix(&key("observations")).map_err(relabel)?;
    if rows < 2 {
        return Err(layout(
            r.path(),
            format!(
                "'{}' has {rows} rows: expected T + 1 ≥ 2",
                key("observations")
            ),
        ));
    }
    let t = rows - 1;
    let (actions, arows, act_dim) = r.matrix(&key("actions")).map_err(relabel)?;
    if arows != t {
        return Err(layout(
            r.path(),
            format!(
                "'{}' has {arows} rows: expected {t} (one fewer than its observations)",
                key("actions")
            ),
        ));
    }
    if out.len == 0 {
        out.obs_dim = obs_dim;
        out.act_dim = act_dim;
    } else if (obs_dim, act_dim) != (out.obs_dim, out.act_dim) {
        return Err(layout(
            r.path(),
            format!(
                "{name} has dims ({obs_dim}, {act_dim}), the first episode ({}, {})",
                out.obs_dim, out.act_dim
            ),
        ));
    }
    let rewards = r.column(&key("rewards"), t).map_err(relabel)?;
    let terminations = r.flags(&key("terminations"), t).map_err(relabel)?;
    let truncations = r.flags(&key("truncations"), t).map_err(relabel)?;
    out.float_bits = out.float_bits.max(r.float_bits(&key("observations")));
    out.observations.extend_from_slice(&obs[..t * obs_dim]);
    if let Some(next) = out.next_observations.as_mut() {
        next.extend_from_slice(&obs[obs_dim..]);
    }
    out.actions.extend_from_slice(&actions);
    out.rewards.extend_from_slice(&rewards);
    out.terminals.extend_from_slice(&terminations);
    out.timeouts.extend_from_slice(&truncations);
    out.len += t;
    Ok(t)
}

#[cfg(feature = "hdf5")]
/// A D4RL-layout error on a key of the main file, said as what it is: a Minari file's.
fn relabel(e: DataError) -> DataError {
    match e {
        DataError::Layout { path, reason } => DataError::Minari { path, reason },
        other => other,
    }
}

#[cfg(feature = "hdf5")]
/// qpos and qvel rows, row-major.
type States = (Vec<f64>, Vec<f64>);

#[cfg(feature = "hdf5")]
/// The state before each of an episode's `t` steps, when its infos record qpos and qvel.
fn episode_states(r: &Reader, name: &str, t: usize) -> Result<Option<States>, DataError> {
    let (qk, vk) = (format!("{name}/infos/qpos"), format!("{name}/infos/qvel"));
    if !(r.exists(&qk) && r.exists(&vk)) {
        return Ok(None);
    }
    let (q, qrows, nq) = r.matrix(&qk).map_err(relabel)?;
    let (v, vrows, nv) = r.matrix(&vk).map_err(relabel)?;
    for (key, rows) in [(&qk, qrows), (&vk, vrows)] {
        if rows != t && rows != t + 1 {
            return Err(DataError::Minari {
                path: r.path().to_path_buf(),
                reason: format!("'{key}' has {rows} rows: expected {t} or {}", t + 1),
            });
        }
    }
    Ok(Some((q[..t * nq].to_vec(), v[..t * nv].to_vec())))
}

/// The marker kind of a Minari directory this program writes (`crate::output::MARKER`).
pub const KIND: &str = "minari-dataset";

/// Writes `data` as a Minari dataset directory at `dir` (atomically, never over an existing path
/// unless `existing` says so), for `env` (a v5 env: Minari has no D4RL variants).
#[cfg(feature = "hdf5")]
pub fn write(
    data: &D4rlDataset,
    env: EnvId,
    dir: &Path,
    existing: Existing,
) -> Result<(), DataError> {
    let write_err = |reason: String| DataError::Write {
        path: dir.to_path_buf(),
        reason,
    };
    let id = gymnasium_id(env).ok_or_else(|| {
        write_err(format!(
            "{env}: Minari datasets are recorded in Gymnasium's v5 envs; this dataset is for a D4RL variant"
        ))
    })?;
    let next = data.next_observations.as_deref().ok_or_else(|| {
        write_err(
            "the dataset has no next_observations, needed for Minari's T + 1 observations per episode"
                .into(),
        )
    })?;
    if data.len == 0 {
        return Err(write_err("the dataset is empty".into()));
    }
    let out = PendingDir::create(dir, existing, KIND)?;
    let data_dir = out.path().join("data");
    std::fs::create_dir(&data_dir).map_err(|e| write_err(e.to_string()))?;
    let episodes = super::prefs::episodes(&data.terminals, &data.timeouts);
    write_episodes(data, next, &episodes, &data_dir.join(MAIN_FILE))
        .map_err(|e| write_err(e.to_string()))?;
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let spec = serde_json::json!({
        "id": id,
        "entry_point": format!("gymnasium.envs.mujoco.{}", entry_point(env.task)),
        "max_episode_steps": 1000,
        "kwargs": {},
    });
    let meta = serde_json::json!({
        "dataset_id": format!("prc/{name}"),
        "env_spec": spec.to_string(),
        "total_episodes": episodes.len(),
        "total_steps": data.len,
        "data_format": "hdf5",
        "author": "prc (dataset export --format minari)",
    });
    let text = serde_json::to_string_pretty(&meta).map_err(|e| write_err(e.to_string()))?;
    std::fs::write(data_dir.join(METADATA_FILE), text).map_err(|e| write_err(e.to_string()))?;
    Ok(out.commit()?)
}

#[cfg(feature = "hdf5")]
fn entry_point(task: Task) -> &'static str {
    match task {
        Task::Hopper => "hopper_v5:HopperEnv",
        Task::Walker2d => "walker2d_v5:Walker2dEnv",
        Task::HalfCheetah => "half_cheetah_v5:HalfCheetahEnv",
    }
}

#[cfg(feature = "hdf5")]
fn write_episodes(
    data: &D4rlDataset,
    next: &[f64],
    episodes: &[(usize, usize)],
    path: &Path,
) -> hdf5::Result<()> {
    let file = without_file_locking().create(path)?;
    let (o, a) = (data.obs_dim, data.act_dim);
    let states = data
        .qpos
        .as_deref()
        .zip(data.qvel.as_deref())
        .map(|(q, v)| (q, v, q.len() / data.len, v.len() / data.len));
    for (i, &(start, end)) in episodes.iter().enumerate() {
        let t = end - start;
        let g = file.create_group(&format!("episode_{i}"))?;
        g.new_attr::<u64>()
            .create("id")?
            .write_scalar(&(i as u64))?;
        g.new_attr::<u64>()
            .create("total_steps")?
            .write_scalar(&(t as u64))?;
        // The reset observation and the one after every step.
        let mut obs = data.observations[start * o..end * o].to_vec();
        obs.extend_from_slice(&next[(end - 1) * o..end * o]);
        g.new_dataset::<f64>()
            .shape((t + 1, o))
            .create("observations")?
            .write_raw(&obs)?;
        // float64 like the observations, so that the values round-trip exactly.
        g.new_dataset::<f64>()
            .shape((t, a))
            .create("actions")?
            .write_raw(&data.actions[start * a..end * a])?;
        g.new_dataset::<f64>()
            .shape(t)
            .create("rewards")?
            .write_raw(&data.rewards[start..end])?;
        g.new_dataset::<bool>()
            .shape(t)
            .create("terminations")?
            .write_raw(&data.terminals[start..end])?;
        g.new_dataset::<bool>()
            .shape(t)
            .create("truncations")?
            .write_raw(&data.timeouts[start..end])?;
        let infos = g.create_group("infos")?;
        if let Some((q, v, nq, nv)) = states {
            infos
                .new_dataset::<f64>()
                .shape((t, nq))
                .create("qpos")?
                .write_raw(&q[start * nq..end * nq])?;
            infos
                .new_dataset::<f64>()
                .shape((t, nv))
                .create("qvel")?
                .write_raw(&v[start * nv..end * nv])?;
        }
    }
    file.flush()
}

#[cfg(all(test, feature = "hdf5"))]
mod tests {
    use super::*;

    /// A Minari directory built key by key as the `minari` package lays it out: two episodes of 2 and
    /// 1 steps, infos with T + 1 rows (reset, then each step) where `with_states`.
    fn hand_built(dir: &Path, env_spec: &str, with_states: [bool; 2]) {
        let data = dir.join("data");
        std::fs::create_dir_all(&data).unwrap();
        let meta = serde_json::json!({"dataset_id": "test/hand-v0", "env_spec": env_spec, "total_episodes": 2});
        std::fs::write(data.join(METADATA_FILE), meta.to_string()).unwrap();
        let f = hdf5::File::create(data.join(MAIN_FILE)).unwrap();
        for (ep, t) in [(0usize, 2usize), (1, 1)] {
            let g = f.create_group(&format!("episode_{ep}")).unwrap();
            let base = 100.0 * ep as f64;
            let obs: Vec<f64> = (0..(t + 1) * 11).map(|i| base + i as f64).collect();
            g.new_dataset::<f64>()
                .shape((t + 1, 11))
                .create("observations")
                .unwrap()
                .write_raw(&obs)
                .unwrap();
            let act: Vec<f32> = (0..t * 3).map(|i| 0.1 * i as f32).collect();
            g.new_dataset::<f32>()
                .shape((t, 3))
                .create("actions")
                .unwrap()
                .write_raw(&act)
                .unwrap();
            let rew: Vec<f64> = (0..t).map(|i| base + i as f64).collect();
            g.new_dataset::<f64>()
                .shape(t)
                .create("rewards")
                .unwrap()
                .write_raw(&rew)
                .unwrap();
            let mut term = vec![false; t];
            term[t - 1] = ep == 0;
            let trunc: Vec<bool> = (0..t).map(|i| ep == 1 && i == t - 1).collect();
            g.new_dataset::<bool>()
                .shape(t)
                .create("terminations")
                .unwrap()
                .write_raw(&term)
                .unwrap();
            g.new_dataset::<bool>()
                .shape(t)
                .create("truncations")
                .unwrap()
                .write_raw(&trunc)
                .unwrap();
            let infos = g.create_group("infos").unwrap();
            if with_states[ep] {
                let q: Vec<f64> = (0..(t + 1) * 6).map(|i| base + 0.5 * i as f64).collect();
                let v: Vec<f64> = (0..(t + 1) * 6).map(|i| -(base + i as f64)).collect();
                infos
                    .new_dataset::<f64>()
                    .shape((t + 1, 6))
                    .create("qpos")
                    .unwrap()
                    .write_raw(&q)
                    .unwrap();
                infos
                    .new_dataset::<f64>()
                    .shape((t + 1, 6))
                    .create("qvel")
                    .unwrap()
                    .write_raw(&v)
                    .unwrap();
            }
        }
    }

    #[test]
    fn reads_the_minari_layout_episode_by_episode() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("hand-v0");
        hand_built(
            &dir,
            r#"{"id": "Hopper-v5", "max_episode_steps": 1000}"#,
            [true, true],
        );
        assert!(is_minari(&dir) && is_minari(&dir.join("data")));
        let d = read(&dir).unwrap();
        assert_eq!((d.len, d.obs_dim, d.act_dim), (3, 11, 3));
        assert_eq!(d.metadata_value("env"), Some("hopper-v5"));
        assert_eq!(d.metadata_value("minari_dataset_id"), Some("test/hand-v0"));
        // Observations: the first T rows of each episode; next observations the last T.
        assert_eq!(d.observation(0)[0], 0.0);
        assert_eq!(d.observation(1)[0], 11.0);
        assert_eq!(d.observation(2)[0], 100.0);
        let next = d.next_observations.as_ref().unwrap();
        assert_eq!((next[0], next[11], next[22]), (11.0, 22.0, 111.0));
        assert_eq!(d.rewards, vec![0.0, 1.0, 100.0]);
        assert_eq!(d.terminals, vec![false, true, false]);
        assert_eq!(d.timeouts, vec![false, false, true]);
        assert_eq!(d.float_bits, 64);
        // States before each step: the first T of the T + 1 info rows.
        let q = d.qpos.as_ref().unwrap();
        assert_eq!(q.len(), 3 * 6);
        assert_eq!((q[0], q[6], q[12]), (0.0, 3.0, 100.0));
        assert_eq!(d.qvel.as_ref().unwrap()[12], -100.0);

        // One episode without states: the dataset records none (verification then says so).
        let dir2 = tmp.path().join("partial-v0");
        hand_built(&dir2, r#"{"id": "Hopper-v5"}"#, [true, false]);
        let d2 = read(&dir2).unwrap();
        assert!(d2.qpos.is_none() && d2.qvel.is_none());
    }

    #[test]
    fn each_episode_group_is_one_episode_and_each_is_read_once() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("cut-v0");
        hand_built(&dir, r#"{"id": "Hopper-v5"}"#, [false, false]);
        // Episode 0's last step neither terminated nor truncated (a recording cut short).
        let main = dir.join("data").join(MAIN_FILE);
        {
            let f = hdf5::File::open_rw(&main).unwrap();
            f.dataset("episode_0/terminations")
                .unwrap()
                .write_raw(&[false, false])
                .unwrap();
        }
        let d = read(&dir).unwrap();
        assert_eq!(d.terminals, vec![false, false, false]);
        assert_eq!(
            d.timeouts,
            vec![false, true, true],
            "the group's end is an episode's"
        );
        assert_eq!(d.episode_count(), 2);
        // A second spelling of episode 0 is refused, not read twice.
        {
            let f = hdf5::File::open_rw(&main).unwrap();
            f.link_soft("/episode_0", "/episode_00").unwrap();
        }
        let e = read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("episode_00") && e.contains("leading zeros"),
            "{e}"
        );
    }

    #[test]
    fn unknown_env_ids_and_broken_layouts_are_errors_naming_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("ant-v0");
        hand_built(&dir, r#"{"id": "Ant-v5"}"#, [false, false]);
        let e = read(&dir).unwrap_err().to_string();
        assert!(
            e.contains("metadata.json") && e.contains("Ant-v5") && e.contains("Hopper-v5"),
            "{e}"
        );
        let dir = tmp.path().join("no-spec-v0");
        hand_built(&dir, r#"{"id": "Hopper-v5"}"#, [false, false]);
        std::fs::write(dir.join("data").join(METADATA_FILE), "{}").unwrap();
        let e = read(&dir).unwrap_err().to_string();
        assert!(e.contains("env_spec"), "{e}");
        let e = read(tmp.path()).unwrap_err().to_string();
        assert!(e.contains("main_data.hdf5"), "{e}");
    }

    #[test]
    fn env_ids_map_both_ways_and_others_are_refused() {
        for name in ["hopper-v5", "walker2d-v5", "halfcheetah-v5"] {
            let env: EnvId = name.parse().unwrap();
            let id = gymnasium_id(env).unwrap();
            assert_eq!(env_for_gymnasium_id(&id).unwrap(), env);
        }
        assert_eq!(gymnasium_id("hopper-d4rl".parse().unwrap()), None);
        for bad in ["Hopper-v4", "Ant-v5", "hopper-d4rl", "Hopper"] {
            let e = env_for_gymnasium_id(bad).unwrap_err();
            assert!(e.contains(bad) && e.contains("Hopper-v5"), "{e}");
        }
    }
}
