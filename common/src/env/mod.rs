//! The MuJoCo locomotion tasks with Gymnasium v5 semantics (docs/envs.md), a D4RL-compatible variant, and a
//! vectorised env. The MJCF models are ours, written from docs/envs.md, and embedded in the binary.
//!
//! The hot path (`Env::step`) allocates nothing: the caller owns the observation buffer.

pub mod error;
#[cfg(feature = "render")]
pub mod render;
mod task;
mod vec_env;

use std::sync::Arc;

use crate::rng::ChaCha12Rng;
use mujoco_rs::mujoco_c::{
    mj_deleteData, mj_forward, mj_makeData, mj_resetData, mj_setConst, mj_setTotalmass, mj_step,
    mjData, mjModel,
};
use mujoco_rs::prelude::{MjData, MjModel};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

pub use error::EnvError;
pub use task::{ENV_NAMES, EnvId, Health, Task, TaskSpec, Variant, VelocityNoise};
pub use vec_env::VecEnv;

const HOPPER_XML: &str = include_str!("mjcf/hopper.xml");
const WALKER2D_XML: &str = include_str!("mjcf/walker2d.xml");
const HALF_CHEETAH_XML: &str = include_str!("mjcf/half_cheetah.xml");

/// Gymnasium's half_cheetah.xml sets `settotalmass="14"`; MuJoCo 3.17 deprecates the attribute, so we apply
/// the same scaling after compilation, exactly as MuJoCo's compiler does (mj_setTotalmass, then mj_setConst).
const HALF_CHEETAH_TOTAL_MASS: f64 = 14.0;

/// The MJCF text of a task and variant, as compiled.
pub fn model_xml(id: EnvId) -> String {
    match id.task {
        Task::Hopper => HOPPER_XML.to_string(),
        Task::Walker2d => {
            let friction = match id.variant {
                Variant::V5 => "1.9",
                Variant::D4rl => "0.9",
            };
            WALKER2D_XML.replace("RIGHT_FOOT_FRICTION", friction)
        }
        Task::HalfCheetah => HALF_CHEETAH_XML.to_string(),
    }
}

/// Compiles the embedded model of `id`.
pub fn load_model(id: EnvId) -> Result<MjModel, EnvError> {
    compile(id, &model_xml(id))
}

/// Compiles `xml` as the model of `id` (its MJCF, or the render model's), with what MuJoCo's compiler
/// no longer does for it, and checks its dimensions.
fn compile(id: EnvId, xml: &str) -> Result<MjModel, EnvError> {
    let model_err = |reason: String| EnvError::Model {
        env: id.to_string(),
        reason,
    };
    let mut model = MjModel::from_xml_string(xml).map_err(|e| model_err(e.to_string()))?;
    if id.task == Task::HalfCheetah {
        // SAFETY: `m` is a valid compiled model; the scratch mjData is made for it and freed right after.
        unsafe {
            let m: *mut mjModel = model.ffi_mut();
            mj_setTotalmass(m, HALF_CHEETAH_TOTAL_MASS);
            let d = mj_makeData(m);
            if d.is_null() {
                return Err(model_err("mj_makeData failed".into()));
            }
            mj_setConst(m, d);
            mj_deleteData(d);
        }
    }
    let spec = id.spec();
    let m = model.ffi();
    let dims = (m.nq as usize, m.nv as usize, m.nu as usize);
    if dims != (spec.nq, spec.nv, spec.nu) {
        return Err(model_err(format!(
            "compiled (nq, nv, nu) = {dims:?}, expected ({}, {}, {})",
            spec.nq, spec.nv, spec.nu
        )));
    }
    Ok(model)
}

/// What one env step returned, with Gymnasium's info terms.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    pub reward: f64,
    /// Unhealthy after the step (Hopper, Walker2d).
    pub terminated: bool,
    /// The 1000-step time limit was reached (Gymnasium's TimeLimit); reported separately from termination.
    pub truncated: bool,
    pub x_velocity: f64,
    pub reward_forward: f64,
    /// Minus the control cost, computed on the action as given (unclipped), as Gymnasium does.
    pub reward_ctrl: f64,
    pub reward_survive: f64,
}

impl StepOutcome {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// One MuJoCo locomotion environment.
pub struct Env {
    id: EnvId,
    spec: &'static TaskSpec,
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    rng: ChaCha12Rng,
    elapsed_steps: u32,
    needs_reset: bool,
    dt: f64,
}

impl Env {
    /// Makes the env and resets it with `seed` (Gymnasium's `reset(seed=seed)`).
    pub fn new(id: EnvId, seed: u64) -> Result<Self, EnvError> {
        Self::with_model(id, Arc::new(load_model(id)?), seed)
    }

    /// Makes an env on an already compiled model (copies of a vectorised env share one model).
    pub fn with_model(id: EnvId, model: Arc<MjModel>, seed: u64) -> Result<Self, EnvError> {
        let spec = id.spec();
        let data = MjData::new(model.clone());
        let init_qpos = model.qpos0().to_vec();
        let dt = model.ffi().opt.timestep * spec.frame_skip as f64;
        let mut env = Env {
            id,
            spec,
            model,
            data,
            init_qpos,
            rng: ChaCha12Rng::seed_from_u64(seed),
            elapsed_steps: 0,
            needs_reset: true,
            dt,
        };
        env.reset();
        Ok(env)
    }

    pub fn id(&self) -> EnvId {
        self.id
    }

    pub fn spec(&self) -> &'static TaskSpec {
        self.spec
    }

    pub fn obs_dim(&self) -> usize {
        self.spec.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.spec.nu
    }

    /// Seconds of simulated time per env step.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn model(&self) -> &Arc<MjModel> {
        &self.model
    }

    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// The model's default pose (`init_qpos` in Gymnasium).
    pub fn init_qpos(&self) -> &[f64] {
        &self.init_qpos
    }

    pub fn elapsed_steps(&self) -> u32 {
        self.elapsed_steps
    }

    /// Reseeds the reset-noise generator (Gymnasium's `reset(seed=…)`).
    pub fn seed(&mut self, seed: u64) {
        self.rng = ChaCha12Rng::seed_from_u64(seed);
    }

    /// `mj_resetData`, then init_qpos + noise and init_qvel (zeros) + noise, then `mj_forward` (docs/envs.md).
    pub fn reset(&mut self) {
        let (model, data) = self.raw();
        // SAFETY: model and data belong together and stay alive for the call.
        unsafe { mj_resetData(model, data) };
        let scale = self.spec.reset_noise_scale;
        let nq = self.spec.nq;
        for i in 0..nq {
            let noise = self.rng.random_range(-scale..scale);
            self.data.qpos_mut()[i] = self.init_qpos[i] + noise;
        }
        for i in 0..self.spec.nv {
            let noise = match self.spec.velocity_noise {
                VelocityNoise::Uniform => self.rng.random_range(-scale..scale),
                VelocityNoise::Normal => scale * self.rng.sample::<f64, _>(StandardNormal),
            };
            self.data.qvel_mut()[i] = noise;
        }
        self.forward();
        self.elapsed_steps = 0;
        self.needs_reset = false;
    }

    /// Puts the simulator in state (qpos, qvel) and recomputes derived quantities (Gymnasium's `set_state`).
    /// The step counter is left as it is.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), EnvError> {
        self.check_state("qpos", qpos, self.spec.nq)?;
        self.check_state("qvel", qvel, self.spec.nv)?;
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.forward();
        self.needs_reset = false;
        Ok(())
    }

    /// Writes the observation of the current state into `obs` (length `obs_dim`).
    pub fn observe(&self, obs: &mut [f64]) {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let np = self.spec.nq - 1;
        obs[..np].copy_from_slice(&qpos[1..]);
        let vel = &mut obs[np..np + self.spec.nv];
        if self.spec.clip_qvel {
            for (o, &v) in vel.iter_mut().zip(qvel) {
                *o = v.clamp(-10.0, 10.0);
            }
        } else {
            vel.copy_from_slice(qvel);
        }
    }

    /// One env step: `frame_skip` MuJoCo steps with ctrl = action, then reward, termination and the time
    /// limit; the next observation goes into `obs`. The action is passed to MuJoCo as given (MuJoCo clamps
    /// ctrl to [-1, 1]; the control cost uses the unclipped action, as in Gymnasium).
    pub fn step<A: Copy + Into<f64>>(
        &mut self,
        action: &[A],
        obs: &mut [f64],
    ) -> Result<StepOutcome, EnvError> {
        if self.needs_reset {
            return Err(EnvError::NeedsReset {
                env: self.id.to_string(),
            });
        }
        let outcome = self.step_physics(action)?;
        self.observe(obs);
        if outcome.done() {
            self.needs_reset = true;
        }
        Ok(outcome)
    }

    /// The physics, reward and termination of one step without the observation (used by `step` and by
    /// dataset verification, which sets arbitrary recorded states).
    pub fn step_physics<A: Copy + Into<f64>>(
        &mut self,
        action: &[A],
    ) -> Result<StepOutcome, EnvError> {
        let nu = self.spec.nu;
        if action.len() != nu {
            return Err(EnvError::ActionDim {
                env: self.id.to_string(),
                expected: nu,
                got: action.len(),
            });
        }
        let mut ctrl_sq = 0.0;
        for (i, &a) in action.iter().enumerate() {
            let a: f64 = a.into();
            if !a.is_finite() {
                return Err(EnvError::NonFiniteAction {
                    env: self.id.to_string(),
                    index: i,
                    value: a,
                });
            }
            ctrl_sq += a * a;
        }
        let x_before = self.data.qpos()[0];
        for (c, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
            *c = a.into();
        }
        let (model, data) = self.raw();
        for _ in 0..self.spec.frame_skip {
            // SAFETY: model and data belong together and stay alive for the call.
            unsafe { mj_step(model, data) };
        }
        let x_velocity = (self.data.qpos()[0] - x_before) / self.dt;
        let healthy = self.is_healthy();
        let terminated = !healthy && self.spec.health != Health::Never;
        let survive = match (self.spec.health, self.id.variant) {
            (Health::Never, _) => 0.0,
            // gym v2 (D4RL) pays the alive bonus on every step, the terminating one included.
            (_, Variant::D4rl) => self.spec.healthy_reward,
            (_, Variant::V5) => {
                if healthy {
                    self.spec.healthy_reward
                } else {
                    0.0
                }
            }
        };
        let reward_forward = self.spec.forward_reward_weight * x_velocity;
        let reward_ctrl = -self.spec.ctrl_cost_weight * ctrl_sq;
        let reward = reward_forward + survive + reward_ctrl;
        self.elapsed_steps += 1;
        let truncated = self.elapsed_steps >= self.spec.max_episode_steps;
        Ok(StepOutcome {
            reward,
            terminated,
            truncated,
            x_velocity,
            reward_forward,
            reward_ctrl,
            reward_survive: survive,
        })
    }

    /// Healthiness of the current state (docs/envs.md), strict inequalities as in Gymnasium's code.
    pub fn is_healthy(&self) -> bool {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let (z, angle) = (qpos[1], qpos[2]);
        match self.spec.health {
            Health::Never => true,
            Health::Walker => 0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0,
            Health::Hopper => {
                let in_range = |v: &f64| -100.0 < *v && *v < 100.0;
                let state_ok = qpos[2..].iter().all(in_range) && qvel.iter().all(in_range);
                // gym v2 also requires the whole state vector to be finite (docs/envs.md).
                let finite_ok = self.id.variant == Variant::V5
                    || (qpos[..2].iter().all(|v| v.is_finite())
                        && qvel.iter().all(|v| v.is_finite()));
                state_ok && finite_ok && 0.7 < z && -0.2 < angle && angle < 0.2
            }
        }
    }

    fn forward(&mut self) {
        let (model, data) = self.raw();
        // SAFETY: model and data belong together and stay alive for the call.
        unsafe { mj_forward(model, data) };
    }

    fn raw(&mut self) -> (*const mjModel, *mut mjData) {
        let model: *const _ = self.model.ffi();
        // SAFETY: we hold the only handle to this mjData.
        let data: *mut _ = unsafe { self.data.ffi_mut() };
        (model, data)
    }

    fn check_state(&self, what: &'static str, v: &[f64], expected: usize) -> Result<(), EnvError> {
        let env = self.id.to_string();
        if v.len() != expected {
            return Err(EnvError::StateDim {
                env,
                what,
                expected,
                got: v.len(),
            });
        }
        if let Some((index, &value)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            return Err(EnvError::NonFiniteState {
                env,
                what,
                index,
                value,
            });
        }
        Ok(())
    }
}
