//! Gymnasium v5 parity: the golden trajectories of docs/envs.md (Gymnasium 1.4.0 + MuJoCo 3.17.0).
//! Protocol: set_state(init_qpos, init_qvel) with no noise, then a_t[k] = 0.8 sin(0.05 t (k + 1)) for
//! t = 1..100, stopping at the first termination.

use prc_common::env::{Env, EnvId};

struct Golden {
    step: usize,
    cumulative_reward: f64,
    obs: &'static [f64],
}

/// Runs the protocol and checks every golden row; returns the step at which the episode terminated.
fn run(env_name: &str, goldens: &[Golden], tolerance: impl Fn(usize) -> f64) -> Option<usize> {
    let id: EnvId = env_name.parse().unwrap();
    let mut env = Env::new(id, 0).unwrap();
    let qpos0 = env.init_qpos().to_vec();
    let qvel0 = vec![0.0; env.spec().nv];
    env.set_state(&qpos0, &qvel0).unwrap();
    let mut obs = vec![0.0; env.obs_dim()];
    let mut action = vec![0.0; env.act_dim()];
    let mut cumulative = 0.0;
    let mut goldens = goldens.iter().peekable();
    for t in 1..=100usize {
        for (k, a) in action.iter_mut().enumerate() {
            *a = 0.8 * (0.05 * t as f64 * (k + 1) as f64).sin();
        }
        let outcome = env.step(&action, &mut obs).unwrap();
        cumulative += outcome.reward;
        if let Some(g) = goldens.next_if(|g| g.step == t) {
            let tol = tolerance(t);
            assert!(
                (cumulative - g.cumulative_reward).abs() <= tol,
                "{env_name} step {t}: cumulative reward {cumulative} vs golden {} (tol {tol})",
                g.cumulative_reward
            );
            for (i, (&o, &e)) in obs.iter().zip(g.obs).enumerate() {
                // Goldens are printed with 10 significant digits: allow for that rounding too.
                let tol_i = tol + 5e-10 * e.abs().max(1e-3);
                assert!(
                    (o - e).abs() <= tol_i,
                    "{env_name} step {t}: obs[{i}] = {o} vs golden {e} (tol {tol_i})"
                );
            }
        }
        if outcome.terminated {
            assert!(
                goldens.peek().is_none(),
                "{env_name} terminated at step {t}, before golden rows"
            );
            return Some(t);
        }
    }
    assert!(goldens.peek().is_none());
    None
}

#[test]
fn hopper_v5_matches_gymnasium() {
    let goldens = [
        Golden {
            step: 1,
            cumulative_reward: 1.003132509,
            obs: &[
                1.249670549,
                0.0001023998466,
                4.590164026e-05,
                8.846558972e-05,
                0.0006791009256,
                0.005100636501,
                -0.08223689615,
                0.01655720536,
                0.006391052917,
                0.01193274492,
                0.1702308374,
            ],
        },
        Golden {
            step: 10,
            cumulative_reward: 10.95413739,
            obs: &[
                1.220588081,
                0.01272775831,
                0.0009619048632,
                0.001283079778,
                0.215560627,
                0.473469454,
                -0.1201736444,
                0.723561352,
                0.004751310721,
                0.001195281961,
                5.840994217,
            ],
        },
        Golden {
            step: 20,
            cumulative_reward: 31.34343765,
            obs: &[
                1.27277823,
                0.1307250033,
                0.00190619565,
                0.002121075866,
                0.8286327044,
                1.260717661,
                0.9157450161,
                1.770460187,
                0.01875206319,
                0.02139690736,
                4.52734211,
            ],
        },
        Golden {
            step: 26,
            cumulative_reward: 43.0759434,
            obs: &[
                1.311273356,
                0.2027331793,
                0.002573429988,
                0.002199751567,
                0.8003465717,
                1.078483358,
                0.5876994869,
                1.452340011,
                0.008540678471,
                -0.01661547858,
                -2.977822153,
            ],
        },
    ];
    assert_eq!(
        run("hopper-v5", &goldens, |_| 1e-8),
        Some(26),
        "terminates on the torso angle at step 26"
    );
}

#[test]
fn walker2d_v5_matches_gymnasium() {
    let goldens = [
        Golden {
            step: 1,
            cumulative_reward: 1.030237463,
            obs: &[
                1.249420707,
                0.001044039837,
                0.0008174458232,
                0.0002278534114,
                0.007074914695,
                0.0007982513884,
                0.0003119120483,
                0.0126919934,
                0.04878220016,
                -0.1445516692,
                0.1548628162,
                0.09271144454,
                0.04059028194,
                1.782140385,
                0.09268203551,
                0.05209702662,
                3.187510028,
            ],
        },
        Golden {
            step: 10,
            cumulative_reward: 10.42525291,
            obs: &[
                1.201710389,
                -0.008366440166,
                0.009676620013,
                0.009590936747,
                1.063348371,
                0.01286971856,
                0.01329098119,
                1.0674468,
                -0.1901685426,
                -0.1184048922,
                -0.3303996244,
                0.05530216838,
                0.1843058937,
                -2.694632876,
                0.1619377809,
                0.02581763572,
                -5.938337805,
            ],
        },
        Golden {
            step: 20,
            cumulative_reward: 13.128443,
            obs: &[
                1.21773877,
                -0.1703389772,
                -0.09642573266,
                0.008844025826,
                0.8209777761,
                0.01568711966,
                -0.08137084422,
                -0.5348130284,
                -1.518999526,
                0.3525660835,
                -4.774762687,
                -3.437032368,
                -0.02742230082,
                -1.075725332,
                -0.219963748,
                -7.362508406,
                0.9944127153,
            ],
        },
        Golden {
            step: 46,
            cumulative_reward: -8.849519473,
            obs: &[
                1.088387901,
                -1.092319952,
                0.005216424518,
                -1.291689206,
                -0.2596205746,
                0.07611336308,
                -1.39708789,
                -0.552726426,
                -1.1563011,
                -6.297667179,
                -10.0,
                -4.151845687,
                -10.0,
                10.0,
                -0.09109650104,
                -10.0,
                10.0,
            ],
        },
    ];
    assert_eq!(
        run("walker2d-v5", &goldens, |_| 1e-8),
        Some(46),
        "terminates on the torso angle at step 46"
    );
}

#[test]
fn halfcheetah_v5_matches_gymnasium() {
    let goldens = [
        Golden {
            step: 1,
            cumulative_reward: 0.08424360722,
            obs: &[
                -0.0157633738,
                -0.01108230372,
                0.01185333418,
                0.03127917449,
                0.04412012537,
                0.04243139215,
                0.0448881862,
                0.05427658741,
                0.1453473998,
                -0.5185079775,
                -0.3025803082,
                0.3872129853,
                0.7605412249,
                1.077934774,
                1.246420097,
                1.280835015,
                1.567048187,
            ],
        },
        Golden {
            step: 10,
            cumulative_reward: 5.152277985,
            obs: &[
                -0.4012993331,
                0.2120892541,
                0.1810634388,
                0.2981175549,
                0.4020448295,
                0.7230586413,
                0.7024960294,
                0.4873411956,
                0.9029359741,
                -0.8418569119,
                1.529700262,
                -0.5781248048,
                -0.3684520506,
                -0.3361337156,
                0.005238773499,
                1.657251429,
                0.5411306535,
            ],
        },
        Golden {
            step: 20,
            cumulative_reward: 7.756747735,
            obs: &[
                0.167185501,
                1.569861596,
                0.3438796544,
                0.3321610562,
                0.05280861365,
                -0.3696761954,
                -0.3284834445,
                -0.02502178457,
                0.1897650928,
                1.587887042,
                3.917193089,
                1.465342987,
                0.2867682192,
                -0.609313353,
                -6.374705852,
                -3.258979168,
                -1.084763057,
            ],
        },
        Golden {
            step: 50,
            cumulative_reward: 4.089816414,
            obs: &[
                -0.5772738803,
                3.302354501,
                0.2583858258,
                -0.3508917785,
                0.38117252,
                -0.2982637355,
                -0.04037743397,
                0.2631122547,
                -0.01008503189,
                -0.0001461869017,
                -0.002624851369,
                -0.3595980483,
                0.08815025219,
                0.3257788498,
                -1.78164405,
                1.526145282,
                -1.769113801,
            ],
        },
        Golden {
            step: 100,
            cumulative_reward: -5.412792287,
            obs: &[
                -0.5772768711,
                3.302349725,
                -0.4033500325,
                -0.2047031822,
                0.2541174251,
                0.5347618215,
                -0.04620304553,
                -0.4188935418,
                0.009333659878,
                -0.000990300654,
                0.001027279654,
                0.01861932474,
                -0.6079649425,
                -0.7456092804,
                1.052177726,
                1.943808831,
                0.4021708004,
            ],
        },
    ];
    // Chaotic after the flip (docs/envs.md): 1e-8 up to step 20; after that our model is bit-identical to
    // Gymnasium's (mj_setTotalmass as the compiler applies it), so the tight bound holds to step 100 too.
    assert_eq!(
        run("halfcheetah-v5", &goldens, |_| 1e-8),
        None,
        "HalfCheetah never terminates"
    );
}

#[test]
fn d4rl_variants_differ_from_v5_as_documented() {
    // Hopper: identical physics; the terminating step also pays the alive bonus (+1 at step 26).
    let mut env = Env::new("hopper-d4rl".parse().unwrap(), 0).unwrap();
    let (q, v) = (env.init_qpos().to_vec(), vec![0.0; 6]);
    env.set_state(&q, &v).unwrap();
    let mut obs = vec![0.0; 11];
    let mut total = 0.0;
    for t in 1..=100usize {
        let a: Vec<f64> = (0..3)
            .map(|k| 0.8 * (0.05 * t as f64 * (k + 1) as f64).sin())
            .collect();
        let out = env.step(&a, &mut obs).unwrap();
        total += out.reward;
        if out.terminated {
            assert_eq!(t, 26);
            assert!((total - (43.0759434 + 1.0)).abs() < 1e-7, "{total}");
            break;
        }
    }
    // Walker: right-foot friction 0.9 changes the trajectory once the right foot slides.
    let run = |name: &str| {
        let mut env = Env::new(name.parse().unwrap(), 0).unwrap();
        let (q, v) = (env.init_qpos().to_vec(), vec![0.0; 9]);
        env.set_state(&q, &v).unwrap();
        let mut obs = vec![0.0; 17];
        for t in 1..=40usize {
            let a: Vec<f64> = (0..6)
                .map(|k| 0.8 * (0.05 * t as f64 * (k + 1) as f64).sin())
                .collect();
            env.step(&a, &mut obs).unwrap();
        }
        obs
    };
    let diff = run("walker2d-v5")
        .iter()
        .zip(run("walker2d-d4rl"))
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        diff > 1e-3,
        "walker2d-d4rl should diverge from v5 within 40 steps, max diff {diff}"
    );
}
