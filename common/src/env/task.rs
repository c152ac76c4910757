//! The three locomotion tasks and their two variants: names, dimensions and the per-task constants of
//! Gymnasium v5 (docs/envs.md) and of the gym-v2 classes D4RL's datasets were made with (docs/envs.md).

use std::fmt;
use std::str::FromStr;

use super::error::EnvError;

/// Which robot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Task {
    Hopper,
    Walker2d,
    HalfCheetah,
}

/// Which semantics: Gymnasium v5, or the D4RL-compatible variant (docs/envs.md): Walker right-foot friction 0.9,
/// the alive bonus also paid on the terminating step, and gym-v2's explicit finiteness check in Hopper.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    V5,
    D4rl,
}

/// An environment name such as `hopper-v5` or `walker2d-d4rl`. It travels with every dataset and model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct EnvId {
    pub task: Task,
    pub variant: Variant,
}

/// Every name [`EnvId::from_str`] accepts.
pub const ENV_NAMES: [&str; 6] = [
    "hopper-v5",
    "hopper-d4rl",
    "walker2d-v5",
    "walker2d-d4rl",
    "halfcheetah-v5",
    "halfcheetah-d4rl",
];

/// How the velocity part of the reset noise is drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VelocityNoise {
    /// U(-scale, scale) per coordinate.
    Uniform,
    /// scale × N(0, 1) per coordinate (HalfCheetah).
    Normal,
}

/// Termination rule of a task; healthiness is evaluated after the physics step with strict inequalities.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Health {
    /// Hopper: every element of state_vector()[2:] in (-100, 100), 0.7 < z, -0.2 < angle < 0.2.
    Hopper,
    /// Walker2d: 0.8 < z < 2.0 and -1 < angle < 1.
    Walker,
    /// HalfCheetah never terminates.
    Never,
}

/// The constants of one task (docs/envs.md).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskSpec {
    pub nq: usize,
    pub nv: usize,
    pub nu: usize,
    pub obs_dim: usize,
    pub frame_skip: usize,
    pub forward_reward_weight: f64,
    pub ctrl_cost_weight: f64,
    /// Alive bonus per healthy step (0 for HalfCheetah).
    pub healthy_reward: f64,
    pub health: Health,
    pub reset_noise_scale: f64,
    pub velocity_noise: VelocityNoise,
    /// Hopper and Walker clip qvel to [-10, 10] in the observation; HalfCheetah does not.
    pub clip_qvel: bool,
    pub max_episode_steps: u32,
}

const HOPPER: TaskSpec = TaskSpec {
    nq: 6,
    nv: 6,
    nu: 3,
    obs_dim: 11,
    frame_skip: 4,
    forward_reward_weight: 1.0,
    ctrl_cost_weight: 1e-3,
    healthy_reward: 1.0,
    health: Health::Hopper,
    reset_noise_scale: 5e-3,
    velocity_noise: VelocityNoise::Uniform,
    clip_qvel: true,
    max_episode_steps: 1000,
};

const WALKER2D: TaskSpec = TaskSpec {
    nq: 9,
    nv: 9,
    nu: 6,
    obs_dim: 17,
    frame_skip: 4,
    forward_reward_weight: 1.0,
    ctrl_cost_weight: 1e-3,
    healthy_reward: 1.0,
    health: Health::Walker,
    reset_noise_scale: 5e-3,
    velocity_noise: VelocityNoise::Uniform,
    clip_qvel: true,
    max_episode_steps: 1000,
};

const HALF_CHEETAH: TaskSpec = TaskSpec {
    nq: 9,
    nv: 9,
    nu: 6,
    obs_dim: 17,
    frame_skip: 5,
    forward_reward_weight: 1.0,
    ctrl_cost_weight: 0.1,
    healthy_reward: 0.0,
    health: Health::Never,
    reset_noise_scale: 0.1,
    velocity_noise: VelocityNoise::Normal,
    clip_qvel: false,
    max_episode_steps: 1000,
};

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::Hopper => "hopper",
            Task::Walker2d => "walker2d",
            Task::HalfCheetah => "halfcheetah",
        }
    }

    pub fn spec(self) -> &'static TaskSpec {
        match self {
            Task::Hopper => &HOPPER,
            Task::Walker2d => &WALKER2D,
            Task::HalfCheetah => &HALF_CHEETAH,
        }
    }
}

impl EnvId {
    pub const fn new(task: Task, variant: Variant) -> Self {
        EnvId { task, variant }
    }

    pub fn spec(self) -> &'static TaskSpec {
        self.task.spec()
    }

    pub fn obs_dim(self) -> usize {
        self.spec().obs_dim
    }

    pub fn act_dim(self) -> usize {
        self.spec().nu
    }
}

impl fmt::Display for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let variant = match self.variant {
            Variant::V5 => "v5",
            Variant::D4rl => "d4rl",
        };
        write!(f, "{}-{}", self.task.name(), variant)
    }
}

impl FromStr for EnvId {
    type Err = EnvError;

    /// Accepts the names in [`ENV_NAMES`], case-insensitively, and Gymnasium's ids (`Hopper-v5`,
    /// `Walker2d-v5`, `HalfCheetah-v5`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.trim().to_ascii_lowercase();
        let unknown = || EnvError::UnknownEnv {
            name: s.to_string(),
        };
        let (task, variant) = lower.rsplit_once('-').ok_or_else(unknown)?;
        let task = match task {
            "hopper" => Task::Hopper,
            "walker2d" | "walker" => Task::Walker2d,
            "halfcheetah" | "half_cheetah" | "cheetah" => Task::HalfCheetah,
            _ => return Err(unknown()),
        };
        let variant = match variant {
            "v5" => Variant::V5,
            "d4rl" => Variant::D4rl,
            _ => return Err(unknown()),
        };
        Ok(EnvId { task, variant })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for name in ENV_NAMES {
            let id: EnvId = name.parse().unwrap();
            assert_eq!(id.to_string(), name);
        }
        assert_eq!(
            "Hopper-v5".parse::<EnvId>().unwrap(),
            EnvId::new(Task::Hopper, Variant::V5)
        );
        assert_eq!(
            "HalfCheetah-v5".parse::<EnvId>().unwrap().task,
            Task::HalfCheetah
        );
    }

    #[test]
    fn unknown_names_are_errors_naming_the_input() {
        for bad in ["hopper", "hopper-v4", "ant-v5", "", "walker2d-v5-x"] {
            let err = bad.parse::<EnvId>().unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains(&format!("'{bad}'")), "{msg}");
            assert!(
                msg.contains("hopper-v5"),
                "the message lists the valid names: {msg}"
            );
        }
    }

    #[test]
    fn dimensions_match_gymnasium() {
        let dims: Vec<_> = [Task::Hopper, Task::Walker2d, Task::HalfCheetah]
            .iter()
            .map(|t| (t.spec().obs_dim, t.spec().nu))
            .collect();
        assert_eq!(dims, vec![(11, 3), (17, 6), (17, 6)]);
    }
}
