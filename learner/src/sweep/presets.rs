//! The sweep's named budgets. `paper` is the paper's protocol (1M env steps and gradient steps); `quick`
//! is what the whole nine-dataset grid with three seeds fits into on a 2-core machine in under two
//! hours (results/quick/README.md has the measured wall time).

pub use crate::pipeline::Budgets;

/// A named preset: its budgets and a line on what it is for.
pub struct Preset {
    pub name: &'static str,
    pub about: &'static str,
    pub budgets: Budgets,
}

pub fn presets() -> [Preset; 2] {
    [
        Preset {
            name: "quick",
            about: "the whole grid (9 datasets × 7 methods × 3 seeds) in under 2 hours on 2 cores",
            budgets: Budgets {
                behaviour_steps: 150_000,
                snapshot_every: 10_000,
                // 150k steps reach D4RL's medium level on HalfCheetah only (Hopper's best was 992,
                // Walker2d's 1355): medium at 1/3 of the best snapshot keeps medium, medium-replay and
                // medium-expert three different datasets, as D4RL's are.
                medium_fraction: Some(1.0 / 3.0),
                transitions: 100_000,
                pairs: Some(10_000),
                reward_steps: 5_000,
                bc_steps: 20_000,
                rl_steps: 50_000,
                radius: 0.5,
                kl_alpha: 0.1,
                offline_steps: 5_000,
                offline_eval_every: 1_000,
                eval_episodes: 5,
            },
        },
        Preset {
            name: "paper",
            about: "the paper's budgets: 1M env steps for RL, 1M gradient steps offline, 1M transitions",
            budgets: Budgets {
                behaviour_steps: 1_000_000,
                snapshot_every: 10_000,
                medium_fraction: None,
                transitions: 1_000_000,
                pairs: Some(50_000),
                reward_steps: 20_000,
                bc_steps: 100_000,
                rl_steps: 1_000_000,
                radius: 0.5,
                kl_alpha: 0.1,
                offline_steps: 1_000_000,
                offline_eval_every: 10_000,
                eval_episodes: 10,
            },
        },
    ]
}

/// The preset called `name`, or an error listing the known ones.
pub fn preset(name: &str) -> anyhow::Result<Preset> {
    presets()
        .into_iter()
        .find(|p| p.name == name)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "--preset {name}: unknown preset; one of: {}",
                presets().map(|p| p.name).join(", ")
            )
        })
}

/// The presets with their budgets, one block each (`sweep --list-presets`).
pub fn describe() -> String {
    let mut out = String::new();
    for p in presets() {
        let b = &p.budgets;
        out += &format!(
            "{}: {}\n  behaviour SAC {} env steps (snapshots every {}; medium: {}), {} transitions per dataset, {} pairs,\n  \
             reward model ≤ {} steps, clones ≤ {} steps, RL {} env steps (PRC r = {}, KL α = {}),\n  \
             offline {} gradient steps (evaluated every {}), {} episodes per evaluation\n",
            p.name,
            p.about,
            b.behaviour_steps,
            b.snapshot_every,
            b.medium_fraction
                .map_or("D4RL's levels".into(), |f| format!(
                    "{f:.2} of the best snapshot"
                )),
            b.transitions,
            b.pairs.map_or("N/40".into(), |n| n.to_string()),
            b.reward_steps,
            b.bc_steps,
            b.rl_steps,
            b.radius,
            b.kl_alpha,
            b.offline_steps,
            b.offline_eval_every,
            b.eval_episodes
        );
    }
    out
}
