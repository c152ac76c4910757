//! Checks a dataset that records its states (`infos/qpos`, `infos/qvel`) against an env, step by step: put
//! the env in the recorded state, apply the recorded action, compare with the recorded next observation,
//! reward and termination. This tells whether a dataset was made in the env version one is about to train in.

use serde::Serialize;

use crate::data::D4rlDataset;
use crate::env::{Env, EnvId};
use crate::error::EnvError;

/// How far a replayed step may differ from the record and still count as the same env.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Tolerances {
    /// An observation element matches if |ours − recorded| ≤ obs_abs + obs_rel × |recorded|.
    pub obs_abs: f64,
    pub obs_rel: f64,
    /// A reward matches if |ours − recorded| ≤ reward_abs + reward_rel × |recorded|.
    pub reward_abs: f64,
    pub reward_rel: f64,
}

impl Tolerances {
    /// float32 records: the replay starts from a state rounded to float32 (relative 6e-8), and the recorded
    /// results are rounded too. Measured on our own float32 records of random and sinusoidal rollouts, the
    /// largest errors stay below 1e-4 (see the tests); these bounds leave headroom for that rounding and no
    /// more: a physics change (Walker foot friction) or a reward change (the alive bonus on the last step)
    /// is many times larger.
    pub const FLOAT32: Tolerances = Tolerances {
        obs_abs: 5e-4,
        obs_rel: 1e-4,
        reward_abs: 1e-3,
        reward_rel: 1e-4,
    };
    /// float64 records (D4RL's medium-replay): rounding is gone, only summation-order differences remain.
    pub const FLOAT64: Tolerances = Tolerances {
        obs_abs: 1e-7,
        obs_rel: 1e-7,
        reward_abs: 1e-6,
        reward_rel: 1e-7,
    };

    pub fn for_float_bits(bits: usize) -> Tolerances {
        if bits >= 64 {
            Self::FLOAT64
        } else {
            Self::FLOAT32
        }
    }
}

/// Where the largest error of a kind was seen.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Worst {
    pub error: f64,
    pub row: usize,
    /// Element index for observations; 0 for rewards.
    pub index: usize,
    pub ours: f64,
    pub recorded: f64,
}

impl Worst {
    fn update(&mut self, error: f64, row: usize, index: usize, ours: f64, recorded: f64) {
        if error > self.error {
            *self = Worst {
                error,
                row,
                index,
                ours,
                recorded,
            };
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct VerifyReport {
    pub env: String,
    pub dataset_env: Option<String>,
    pub steps: usize,
    /// Steps with a recorded next observation to compare (all but episode ends without next_observations).
    pub obs_compared: usize,
    pub max_obs_error: Worst,
    pub max_reward_error: Worst,
    /// Recorded observation vs the observation of the recorded state (the rounding floor).
    pub max_state_obs_error: Worst,
    /// Rows (counted once each) whose observation, reward or termination differed beyond the
    /// tolerances but lies within what the stored precision of the state allows: replayed from states
    /// perturbed within the float32 rounding of each stored value, the recorded result is inside (twice)
    /// the spread of the replays. A genuine float32 record has a few such rows at contacts, where the
    /// rounding (≈ 5e-8 in qpos) is amplified; they are not counted as mismatches below.
    pub precision_rows: usize,
    /// The first few of them.
    pub precision_row_list: Vec<usize>,
    pub obs_mismatches: usize,
    pub reward_mismatches: usize,
    pub termination_mismatches: usize,
    /// The first few rows where termination disagreed.
    pub termination_mismatch_rows: Vec<usize>,
    pub tolerances: Tolerances,
    pub matches: bool,
}

/// Why a dataset cannot be verified against an env at all (as opposed to not matching it).
#[derive(Debug, thiserror::Error)]
pub enum VerifyError {
    #[error("the dataset has no infos/qpos and infos/qvel: verification replays recorded states")]
    NoStates,
    #[error("dataset dimensions {what} = {got}, but {env} has {expected}")]
    Dims {
        env: String,
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error(transparent)]
    Env(#[from] EnvError),
}

impl VerifyReport {
    /// Counts row `i`'s mismatches (observation, reward, termination), or the row as consistent within
    /// the stored precision when the recheck `explained` them.
    fn tally(
        &mut self,
        i: usize,
        [obs_bad, reward_bad, termination_bad]: [bool; 3],
        explained: bool,
    ) {
        if explained {
            self.precision_rows += 1;
            if self.precision_row_list.len() < 10 {
                self.precision_row_list.push(i);
            }
            return;
        }
        self.obs_mismatches += usize::from(obs_bad);
        self.reward_mismatches += usize::from(reward_bad);
        if termination_bad {
            self.termination_mismatches += 1;
            if self.termination_mismatch_rows.len() < 10 {
                self.termination_mismatch_rows.push(i);
            }
        }
    }

    /// The report before the first row is replayed.
    fn nothing_compared(env: &str, data: &D4rlDataset, tol: Tolerances) -> Self {
        VerifyReport {
            env: env.to_string(),
            dataset_env: data.metadata_value("env").map(str::to_string),
            steps: data.len,
            obs_compared: 0,
            max_obs_error: Worst::default(),
            max_reward_error: Worst::default(),
            max_state_obs_error: Worst::default(),
            precision_rows: 0,
            precision_row_list: vec![],
            obs_mismatches: 0,
            reward_mismatches: 0,
            termination_mismatches: 0,
            termination_mismatch_rows: vec![],
            tolerances: tol,
            matches: false,
        }
    }
}

/// Replays every recorded step of `data` in `env_id`.
pub fn verify(
    data: &D4rlDataset,
    env_id: EnvId,
    tol: Tolerances,
) -> Result<VerifyReport, VerifyError> {
    let spec = env_id.spec();
    let env_name = env_id.to_string();
    let dims = |what, expected, got| {
        if expected == got {
            Ok(())
        } else {
            Err(VerifyError::Dims {
                env: env_name.clone(),
                what,
                expected,
                got,
            })
        }
    };
    dims("obs_dim", spec.obs_dim, data.obs_dim)?;
    dims("act_dim", spec.nu, data.act_dim)?;
    let (nq, nv) = data.state_dims().ok_or(VerifyError::NoStates)?;
    dims("nq (infos/qpos columns)", spec.nq, nq)?;
    dims("nv (infos/qvel columns)", spec.nv, nv)?;
    let (qpos, qvel) = (
        data.qpos.as_deref().unwrap_or_default(),
        data.qvel.as_deref().unwrap_or_default(),
    );

    let mut env = Env::new(env_id, 0)?;
    let mut ours = vec![0.0; spec.obs_dim];
    let mut report = VerifyReport::nothing_compared(&env_name, data, tol);
    let obs_ok = |o: f64, r: f64| (o - r).abs() <= tol.obs_abs + tol.obs_rel * r.abs();
    let mut rechecked = 0;
    for i in 0..data.len {
        env.set_state(&qpos[i * nq..(i + 1) * nq], &qvel[i * nv..(i + 1) * nv])?;
        env.observe(&mut ours);
        for (k, (&o, &r)) in ours.iter().zip(data.observation(i)).enumerate() {
            report.max_state_obs_error.update((o - r).abs(), i, k, o, r);
        }
        let out = env.step_physics(data.action(i))?;
        env.observe(&mut ours);
        let episode_end = data.terminals[i] || data.timeouts[i];
        let recorded_next = match &data.next_observations {
            Some(next) => Some(&next[i * spec.obs_dim..(i + 1) * spec.obs_dim]),
            None if !episode_end && i + 1 < data.len => Some(data.observation(i + 1)),
            None => None,
        };
        let obs_bad =
            recorded_next.is_some_and(|next| ours.iter().zip(next).any(|(&o, &r)| !obs_ok(o, r)));
        let r = data.rewards[i];
        let reward_bad = (out.reward - r).abs() > tol.reward_abs + tol.reward_rel * r.abs();
        // D4RL's collector forces terminals to false on timeout steps, whatever the env said.
        let termination_bad = !data.timeouts[i] && out.terminated != data.terminals[i];
        if let Some(next) = recorded_next {
            report.obs_compared += 1;
            for (k, (&o, &r)) in ours.iter().zip(next).enumerate() {
                report.max_obs_error.update((o - r).abs(), i, k, o, r);
            }
        }
        report
            .max_reward_error
            .update((out.reward - r).abs(), i, 0, out.reward, r);
        let suspect = obs_bad || reward_bad || termination_bad;
        // Past a few hundred rechecked rows the dataset is foreign whatever they say; stop paying the
        // replays.
        let mut explained = false;
        if suspect && data.value_bits() < 64 && rechecked < MAX_RECHECKED {
            rechecked += 1;
            explained = within_stored_precision(&mut env, data, i, recorded_next, tol)?;
        }
        report.tally(i, [obs_bad, reward_bad, termination_bad], explained);
    }
    report.matches = report.obs_mismatches == 0
        && report.reward_mismatches == 0
        && report.termination_mismatches == 0;
    Ok(report)
}

/// Replays of a row from perturbed states.
const PERTURBED_REPLAYS: u64 = 32;
/// Mismatching rows rechecked against the stored precision, at most.
const MAX_RECHECKED: usize = 500;

/// Whether row `i`'s recorded result is what its stored state allows, given that the state was stored
/// rounded to float32: the row is replayed from [`PERTURBED_REPLAYS`] states, each stored value moved
/// by a uniform draw within its float32 rounding interval (± half a unit in the last place; seeded by
/// the row, so the verdict is the same every time), and the recorded next observation and reward must
/// lie within the tolerance plus twice the replays' spread around the unperturbed replay, and the
/// recorded termination must be among the replays' outcomes.
fn within_stored_precision(
    env: &mut Env,
    data: &D4rlDataset,
    i: usize,
    recorded_next: Option<&[f64]>,
    tol: Tolerances,
) -> Result<bool, VerifyError> {
    let (nq, nv) = data.state_dims().ok_or(VerifyError::NoStates)?;
    let qpos = &data.qpos.as_deref().unwrap_or_default()[i * nq..(i + 1) * nq];
    let qvel = &data.qvel.as_deref().unwrap_or_default()[i * nv..(i + 1) * nv];
    let dim = data.obs_dim;
    let replay = |env: &mut Env, q: &[f64], v: &[f64], obs: &mut [f64]| {
        env.set_state(q, v)?;
        let out = env.step_physics(data.action(i))?;
        env.observe(obs);
        Ok::<_, VerifyError>(out)
    };
    let mut center = vec![0.0; dim];
    let base = replay(env, qpos, qvel, &mut center)?;
    let mut spread = vec![0.0f64; dim];
    let mut reward_spread = 0.0f64;
    let mut terminations = [false; 2];
    terminations[usize::from(base.terminated)] = true;
    let (mut q, mut v, mut obs) = (qpos.to_vec(), qvel.to_vec(), vec![0.0; dim]);
    let mut rng = SplitMix64(0x5eed_0000_0000_0000 ^ i as u64);
    for _ in 0..PERTURBED_REPLAYS {
        for (x, &stored) in q.iter_mut().zip(qpos).chain(v.iter_mut().zip(qvel)) {
            *x = stored + (rng.unit() - 0.5) * ulp32(stored);
        }
        let out = replay(env, &q, &v, &mut obs)?;
        for ((s, &o), &c) in spread.iter_mut().zip(&obs).zip(&center) {
            *s = s.max((o - c).abs());
        }
        reward_spread = reward_spread.max((out.reward - base.reward).abs());
        terminations[usize::from(out.terminated)] = true;
    }
    let obs_within = recorded_next.is_none_or(|next| {
        next.iter()
            .zip(&center)
            .zip(&spread)
            .all(|((&r, &c), &s)| (r - c).abs() <= tol.obs_abs + tol.obs_rel * r.abs() + 2.0 * s)
    });
    let r = data.rewards[i];
    let reward_within =
        (r - base.reward).abs() <= tol.reward_abs + tol.reward_rel * r.abs() + 2.0 * reward_spread;
    let termination_within = data.timeouts[i] || terminations[usize::from(data.terminals[i])];
    Ok(obs_within && reward_within && termination_within)
}

/// The spacing of float32 values at `x`: the width of the interval a float32 record of `x` stands for.
fn ulp32(x: f64) -> f64 {
    let f = (x as f32).abs();
    if !f.is_finite() {
        return 0.0;
    }
    (f32::from_bits(f.to_bits() + 1) - f) as f64
}

/// A small fixed generator (SplitMix64): the perturbations are part of the verdict, so they must not
/// depend on a library's choice of algorithm.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}
