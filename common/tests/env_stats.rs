//! Statistical and behavioural checks of the envs: uniform-random returns against docs/envs.md, reset noise,
//! seeding, bad input, and the vectorised env's auto-reset bookkeeping.

use prc_common::EnvError;
use prc_common::env::{Env, EnvId, VecEnv};
use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// Returns and lengths of `episodes` uniform-random episodes.
fn random_episodes(name: &str, episodes: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let id: EnvId = name.parse().unwrap();
    let mut env = Env::new(id, seed).unwrap();
    let mut rng = ChaCha12Rng::seed_from_u64(seed ^ 0x5eed);
    let mut obs = vec![0.0; env.obs_dim()];
    let mut action = vec![0.0f64; env.act_dim()];
    let (mut returns, mut lengths) = (vec![], vec![]);
    for _ in 0..episodes {
        env.reset();
        let (mut ret, mut len) = (0.0, 0.0);
        loop {
            action
                .iter_mut()
                .for_each(|a| *a = rng.random_range(-1.0..1.0));
            let out = env.step(&action, &mut obs).unwrap();
            ret += out.reward;
            len += 1.0;
            if out.done() {
                break;
            }
        }
        returns.push(ret);
        lengths.push(len);
    }
    (returns, lengths)
}

#[test]
fn uniform_random_returns_match_gymnasium_statistics() {
    // docs/envs.md (Gymnasium v5, 200 / 50 / 200 episodes): hopper 18.0 ± 19.8 (length ≈ 23),
    // halfcheetah −278.5 ± 93.6 (length 1000), walker2d 2.1 ± 7.8 (length ≈ 22).
    // Bounds: about 4 standard errors of the difference of the two sample means.
    let (r, l) = random_episodes("hopper-v5", 600, 1);
    let ((rm, rs), (lm, _)) = (mean_std(&r), mean_std(&l));
    assert!(
        (rm - 18.0).abs() < 6.5 && (rs / 19.8 - 1.0).abs() < 0.3,
        "hopper return {rm} ± {rs}"
    );
    assert!((lm - 23.0).abs() < 4.0, "hopper length {lm}");

    let (r, l) = random_episodes("walker2d-v5", 600, 2);
    let ((rm, rs), (lm, _)) = (mean_std(&r), mean_std(&l));
    assert!(
        (rm - 2.1).abs() < 2.6 && (rs / 7.8 - 1.0).abs() < 0.3,
        "walker2d return {rm} ± {rs}"
    );
    assert!((lm - 22.0).abs() < 4.0, "walker2d length {lm}");

    let (r, l) = random_episodes("halfcheetah-v5", 100, 3);
    let (rm, rs) = mean_std(&r);
    assert!(
        (rm - -278.5).abs() < 60.0 && (rs / 93.6 - 1.0).abs() < 0.35,
        "halfcheetah return {rm} ± {rs}"
    );
    assert!(
        l.iter().all(|&x| x == 1000.0),
        "halfcheetah only truncates, at 1000 steps"
    );
}

#[test]
fn reset_noise_has_gymnasium_distributions() {
    // Hopper: qpos and qvel noise U(-0.005, 0.005); HalfCheetah: qpos U(-0.1, 0.1), qvel 0.1 × N(0, 1).
    let draws = 4000;
    let collect = |name: &str| {
        let mut env = Env::new(name.parse().unwrap(), 7).unwrap();
        let init = env.init_qpos().to_vec();
        let (mut dq, mut dv) = (vec![], vec![]);
        for _ in 0..draws {
            env.reset();
            dq.extend(env.qpos().iter().zip(&init).map(|(q, q0)| q - q0));
            dv.extend_from_slice(env.qvel());
        }
        (dq, dv)
    };
    let (dq, dv) = collect("hopper-v5");
    for d in [&dq, &dv] {
        let (m, s) = mean_std(d);
        assert!(
            d.iter().all(|x| x.abs() <= 0.005),
            "uniform noise stays in ±0.005"
        );
        assert!(m.abs() < 1e-4, "mean {m}");
        assert!(
            (s - 0.005 / 3f64.sqrt()).abs() < 5e-5,
            "std {s} vs {}",
            0.005 / 3f64.sqrt()
        );
    }
    let (dq, dv) = collect("halfcheetah-v5");
    let (m, s) = mean_std(&dq);
    assert!(
        dq.iter().all(|x| x.abs() <= 0.1) && m.abs() < 2e-3 && (s - 0.1 / 3f64.sqrt()).abs() < 1e-3
    );
    let (m, s) = mean_std(&dv);
    assert!(
        m.abs() < 2e-3 && (s - 0.1).abs() < 2e-3,
        "normal qvel noise: {m} ± {s}"
    );
    // A normal, not a uniform: about 31.7 % of draws lie beyond one standard deviation (uniform: 42 %).
    let beyond = dv.iter().filter(|x| x.abs() > 0.1).count() as f64 / dv.len() as f64;
    assert!(
        (beyond - 0.3173).abs() < 0.01,
        "fraction beyond 1σ: {beyond}"
    );
}

#[test]
fn seeding_is_deterministic() {
    let id: EnvId = "walker2d-v5".parse().unwrap();
    let state = |seed| {
        let env = Env::new(id, seed).unwrap();
        (env.qpos().to_vec(), env.qvel().to_vec())
    };
    assert_eq!(state(11), state(11));
    assert_ne!(state(11), state(12));
    let mut env = Env::new(id, 11).unwrap();
    env.reset();
    env.seed(11);
    env.reset();
    assert_eq!((env.qpos().to_vec(), env.qvel().to_vec()), state(11));
}

#[test]
fn bad_actions_are_errors_and_leave_the_state_alone() {
    let mut env = Env::new("hopper-v5".parse().unwrap(), 0).unwrap();
    let mut obs = vec![0.0; 11];
    let before = env.qpos().to_vec();
    match env.step(&[0.1, 0.2], &mut obs) {
        Err(EnvError::ActionDim {
            expected: 3,
            got: 2,
            ..
        }) => {}
        other => panic!("expected ActionDim, got {other:?}"),
    }
    match env.step(&[0.1, f64::NAN, 0.0], &mut obs) {
        Err(e @ EnvError::NonFiniteAction { index: 1, .. }) => {
            assert!(e.to_string().contains("hopper-v5"))
        }
        other => panic!("expected NonFiniteAction, got {other:?}"),
    }
    assert!(matches!(
        env.step(&[f32::INFINITY, 0.0, 0.0], &mut obs),
        Err(EnvError::NonFiniteAction { index: 0, .. })
    ));
    assert_eq!(
        env.qpos(),
        &before[..],
        "a rejected action must not step the simulator"
    );
    assert!(matches!(
        env.set_state(&[0.0; 5], &[0.0; 6]),
        Err(EnvError::StateDim { what: "qpos", .. })
    ));
    assert!(matches!(
        env.set_state(&[0.0; 6], &[f64::NAN; 6]),
        Err(EnvError::NonFiniteState { what: "qvel", .. })
    ));
    // After the episode ends, stepping again without a reset is an error, not silent garbage.
    loop {
        if env.step(&[1.0, -1.0, 1.0], &mut obs).unwrap().done() {
            break;
        }
    }
    assert!(matches!(
        env.step(&[0.0; 3], &mut obs),
        Err(EnvError::NeedsReset { .. })
    ));
    env.reset();
    assert!(env.step(&[0.0; 3], &mut obs).is_ok());
}

#[test]
fn out_of_range_actions_are_clamped_by_mujoco_but_cost_unclipped() {
    // docs/envs.md: (5, -3, 2) and (1, -1, 1) give identical next observations, different control costs.
    let step = |a: [f64; 3]| {
        let mut env = Env::new("hopper-v5".parse().unwrap(), 3).unwrap();
        let mut obs = vec![0.0; 11];
        let out = env.step(&a, &mut obs).unwrap();
        (obs, out.reward_ctrl)
    };
    let (o1, c1) = step([5.0, -3.0, 2.0]);
    let (o2, c2) = step([1.0, -1.0, 1.0]);
    assert_eq!(o1, o2);
    assert!(
        (c1 - -0.038).abs() < 1e-12 && (c2 - -0.003).abs() < 1e-12,
        "{c1} {c2}"
    );
}

#[test]
fn vec_env_auto_resets_and_accounts_episodes() {
    let id: EnvId = "hopper-v5".parse().unwrap();
    let n = 4;
    let mut venv = VecEnv::new(id, n, 100).unwrap();
    // Copy i follows exactly the trajectory of a single env seeded with 100 + i.
    let mut single = Env::new(id, 102).unwrap();
    let mut single_obs = vec![0.0; 11];
    single.observe(&mut single_obs);
    assert_eq!(&venv.observations()[2 * 11..3 * 11], &single_obs[..]);
    let mut rng = ChaCha12Rng::seed_from_u64(5);
    let mut actions = vec![0.0f32; n * 3];
    let mut returns = vec![0.0; n];
    let mut finished = 0;
    for _ in 0..500 {
        actions
            .iter_mut()
            .for_each(|a| *a = rng.random_range(-1.0..1.0));
        venv.step(&actions).unwrap();
        let out = single.step(&actions[6..9], &mut single_obs).unwrap();
        assert_eq!(venv.next_observation(2), &single_obs[..]);
        if out.done() {
            single.reset();
            single.observe(&mut single_obs);
            assert_eq!(
                &venv.observations()[2 * 11..3 * 11],
                &single_obs[..],
                "reset obs is the next input"
            );
        }
        for (i, ret_i) in returns.iter_mut().enumerate() {
            *ret_i += venv.outcomes()[i].reward;
            if let Some((ret, len)) = venv.finished_episode(i) {
                assert!((ret - *ret_i).abs() < 1e-9 && len >= 1);
                *ret_i = 0.0;
                finished += 1;
            }
        }
    }
    assert!(
        finished > 40,
        "random hopper episodes last ≈ 23 steps: {finished} finished"
    );
    assert!(matches!(
        venv.step(&actions[..5]),
        Err(EnvError::ActionDim {
            expected: 12,
            got: 5,
            ..
        })
    ));
    assert!(matches!(VecEnv::new(id, 0, 0), Err(EnvError::NoCopies(0))));
}
