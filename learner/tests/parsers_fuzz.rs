//! Property tests of the learner's parsers of user files (a bounded number of cases, so they run in
//! CI): preference files and run configs (`config.toml`), damaged byte by byte and value by value. Each
//! must be read or refused with an error; none may panic, and what is accepted satisfies the checks the
//! training code relies on.

use prc_common::data::{D4rlDataset, record_episodes};
use prc_common::env::{Env, EnvId};
use prc_common::rng::ChaCha12Rng;
use prc_learner::datasets::prefs;
use prc_learner::online::config::TrainConfig;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

fn rollout(steps: usize) -> D4rlDataset {
    let id: EnvId = "hopper-v5".parse().unwrap();
    let mut env = Env::new(id, 3).unwrap();
    let mut rng = ChaCha12Rng::seed_from_u64(3);
    let rec = record_episodes(&mut env, steps, |_, a| {
        a.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
        -2.0
    })
    .unwrap();
    rec.finish(vec![("env".into(), id.to_string())])
}

/// A JSON or TOML value a damaged file might hold instead of the right one.
fn wrong_value() -> impl Strategy<Value = serde_json::Value> {
    prop_oneof![
        any::<i64>().prop_map(serde_json::Value::from),
        any::<f64>()
            .prop_filter("JSON numbers are finite", |x| x.is_finite())
            .prop_map(serde_json::Value::from),
        Just(serde_json::Value::from(-1)),
        Just(serde_json::Value::from(0)),
        Just(serde_json::Value::from(u64::MAX)),
        "[a-z]{0,8}".prop_map(serde_json::Value::from),
        Just(serde_json::json!([])),
        Just(serde_json::Value::Null),
    ]
}

/// Replaces the `k`-th scalar (depth first) of `v` by `x`.
fn replace_scalar(v: &mut serde_json::Value, k: &mut usize, x: &serde_json::Value) -> bool {
    match v {
        serde_json::Value::Array(a) => a.iter_mut().any(|e| replace_scalar(e, k, x)),
        serde_json::Value::Object(o) => o.values_mut().any(|e| replace_scalar(e, k, x)),
        scalar => {
            if *k == 0 {
                *scalar = x.clone();
                true
            } else {
                *k -= 1;
                false
            }
        }
    }
}

fn text_damage() -> impl Strategy<Value = (usize, usize, String)> {
    (any::<usize>(), 0usize..20, "[ -~]{0,12}")
}

fn damage_text(text: &str, (at, cut, insert): &(usize, usize, String)) -> String {
    let chars: Vec<char> = text.chars().collect();
    let at = at % chars.len().max(1);
    let end = (at + cut).min(chars.len());
    chars[..at]
        .iter()
        .chain(insert.chars().collect::<Vec<_>>().iter())
        .chain(&chars[end..])
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_preference_file_is_read_or_refused_never_a_panic(
        k in 0usize..400,
        x in wrong_value(),
        raw in text_damage(),
        byte_level in any::<bool>(),
    ) {
        let data = rollout(600);
        let set = prc_common::data::prefs::build(
            &data.rewards, &data.terminals, &data.timeouts, &data.content_hash(),
            prc_common::data::prefs::PairMode::NonOverlapping,
            prc_common::data::prefs::RewardScale::MinMax, prc_common::data::prefs::CLIP_LEN, 0,
        );
        let good = serde_json::to_string(&set).unwrap();
        let bad = if byte_level {
            damage_text(&good, &raw)
        } else {
            let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
            let mut k = k;
            replace_scalar(&mut v, &mut k, &x);
            v.to_string()
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.json");
        std::fs::write(&path, bad).unwrap();
        if let Ok(p) = prefs::read_for(&path, &data) {
            prop_assert!(p.validate().is_ok());
            prop_assert!(p.validate_episodes(&data.terminals, &data.timeouts).is_ok());
            prop_assert!(p.pairs.iter().enumerate().all(|(i, &(a, b))| a.max(b) as usize + p.clip_len_of(i) <= data.len));
        }
    }

    #[test]
    fn a_damaged_run_config_is_read_or_refused_never_a_panic(
        k in 0usize..80,
        x in wrong_value(),
        raw in text_damage(),
        byte_level in any::<bool>(),
    ) {
        #[derive(clap::Parser)]
        struct Train {
            #[command(flatten)]
            args: prc_learner::cli::train::TrainArgs,
        }
        let args = <Train as clap::Parser>::try_parse_from(
            ["prc-learner", "--env=hopper-v5", "--algo=sac", "--run-dir=/nonexistent"],
        ).unwrap().args;
        let good = toml::to_string(&prc_learner::cli::train::resolve(&args).unwrap()).unwrap();
        let bad = if byte_level {
            damage_text(&good, &raw)
        } else {
            let mut v: serde_json::Value = serde_json::to_value(toml::from_str::<toml::Value>(&good).unwrap()).unwrap();
            let mut k = k;
            replace_scalar(&mut v, &mut k, &x);
            match toml::to_string(&v) {
                Ok(t) => t,
                Err(_) => return Ok(()), // not expressible in TOML (null)
            }
        };
        if let Ok(cfg) = toml::from_str::<TrainConfig>(&bad) && cfg.validate().is_ok() {
            prop_assert!(cfg.env_steps > 0 && cfg.eval_every > 0 && cfg.checkpoint_every > 0);
            prop_assert!(cfg.actors > 0 && cfg.sac.batch_size > 0);
        }
    }
}
