//! Reading and writing datasets as the commands do: the output format from the file name, atomic writes
//! through `prc_common::output`, the env a dataset is for, uniform-random rollouts.

use std::path::Path;

use anyhow::Result;
use prc_common::data::{D4rlDataset, native, record_episodes};
use prc_common::env::{Env, EnvId};
use prc_common::output::Existing;
use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Native,
    Hdf5,
}

impl Format {
    /// `.prcd` is native; anything else is written as D4RL-layout HDF5.
    pub fn for_output(path: &Path) -> Format {
        match path.extension().and_then(|e| e.to_str()) {
            Some("prcd") => Format::Native,
            _ => Format::Hdf5,
        }
    }
}

/// Writes a dataset in `format`, as one atomic output (see `prc_common::output`).
pub fn write(data: &D4rlDataset, path: &Path, format: Format, existing: Existing) -> Result<()> {
    match format {
        Format::Native => native::write(data, path, existing)?,
        Format::Hdf5 => data.write(path, existing)?,
    }
    Ok(())
}

/// `steps` transitions of uniform-random actions (whole episodes, the last one cut), states recorded.
pub fn rollout_uniform(env_id: EnvId, steps: usize, seed: u64) -> Result<D4rlDataset> {
    let mut env = Env::new(env_id, seed)?;
    let mut rng = ChaCha12Rng::seed_from_u64(seed.wrapping_add(0x9e37_79b9));
    // Uniform density on [-1, 1]^n: log-prob = -n ln 2.
    let log_prob = -(env_id.act_dim() as f64) * 2f64.ln();
    let rec = record_episodes(&mut env, steps, |_, a| {
        a.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
        log_prob
    })?;
    Ok(rec.finish(vec![]))
}

/// The env a dataset's models are for: `--env` if given, else the env the dataset records.
/// Refuses, before it is made, a dataset of `n` transitions of `env` that would not fit in memory
/// (observations and next observations, actions, rewards, flags and states, as f64, held twice while
/// the file is written); `flag` names what the user typed.
pub fn check_dataset_fits(flag: &str, n: u64, env: EnvId) -> Result<()> {
    let (obs, act) = (env.obs_dim() as f64, env.act_dim() as f64);
    // qpos + qvel have about as many values as an observation.
    let per_transition = (3.0 * obs + act + 1.0) * 8.0 + 2.0;
    prc_common::machine::check_fits(&format!("{flag} {n}"), 2.0 * per_transition * n as f64)
        .map_err(|e| anyhow::anyhow!("{e}"))
}

pub fn dataset_env(
    explicit: Option<EnvId>,
    data: &D4rlDataset,
    path: &std::path::Path,
) -> Result<EnvId> {
    use anyhow::Context;
    let recorded = data.metadata_value("env");
    if let (Some(e), Some(name)) = (explicit, recorded)
        && let Ok(r) = name.parse::<EnvId>()
        && r != e
    {
        // The dimensions may agree (halfcheetah and walker2d are both 17 / 6) where the data do not.
        anyhow::bail!(
            "--env {e}: {} was recorded in {r}; a dataset trains and is evaluated in the env it was recorded in (leave out --env, or pass --env {r})",
            path.display()
        );
    }
    match (explicit, recorded) {
        (Some(e), _) => Ok(e),
        (None, Some(name)) => name
            .parse()
            .with_context(|| format!("{}: metadata env", path.display())),
        (None, None) => anyhow::bail!(
            "{}: the dataset does not record its env; pass --env",
            path.display()
        ),
    }
}

/// The dataset's rows as [s, a] in f32, what reward models read.
pub fn sa_rows(d: &D4rlDataset) -> Vec<f32> {
    let mut sa = Vec::with_capacity(d.len * (d.obs_dim + d.act_dim));
    for i in 0..d.len {
        sa.extend(
            d.observation(i)
                .iter()
                .chain(d.action(i))
                .map(|&x| x as f32),
        );
    }
    sa
}

/// û(s, a) for every step of the dataset (batched native forward pass).
pub fn learned_rewards(
    d: &prc_common::data::D4rlDataset,
    model: &prc_common::nets::file::MlpFile,
) -> Result<Vec<f64>> {
    const CHUNK: usize = 1024;
    let mut net = prc_common::nets::inference::MlpForward::new(&model.spec, CHUNK);
    net.load_flat(&model.params)?;
    let width = d.obs_dim + d.act_dim;
    let mut sa = vec![0f32; CHUNK * width];
    let mut out = Vec::with_capacity(d.len);
    for start in (0..d.len).step_by(CHUNK) {
        let n = CHUNK.min(d.len - start);
        for (k, row) in sa.chunks_exact_mut(width).take(n).enumerate() {
            let i = start + k;
            for (x, &v) in row
                .iter_mut()
                .zip(d.observation(i).iter().chain(d.action(i)))
            {
                *x = v as f32;
            }
        }
        out.extend(net.forward(&sa[..n * width], n).iter().map(|&r| r as f64));
    }
    Ok(out)
}
