//! Property tests of the parsers of user files (a bounded number of cases, so they run in CI): damaged
//! native datasets, damaged safetensors model files, Minari directories with damaged metadata, and HDF5
//! files of the D4RL layout with wrong shapes, dtypes and values. Each must be read or refused with an error; none may panic.
//!
//! (HDF5 files are damaged at the level of their content, not their bytes: the HDF5 C library itself
//! is not hardened against arbitrary bytes, and a crash inside it would not be ours to fix.)

use prc_common::data::{D4rlDataset, NativeDataset, native, read_any, record_episodes};
use prc_common::env::{Env, EnvId};
use prc_common::nets::file::{MlpFile, ModelKind, TensorFile};
use prc_common::nets::{Hidden, MlpSpec, Output};
use prc_common::output::Existing;
use prc_common::rng::ChaCha12Rng;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};

fn rollout(steps: usize) -> D4rlDataset {
    let id: EnvId = "hopper-v5".parse().unwrap();
    let mut env = Env::new(id, 1).unwrap();
    let mut rng = ChaCha12Rng::seed_from_u64(1);
    let rec = record_episodes(&mut env, steps, |_, a| {
        a.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
        -2.0
    })
    .unwrap();
    rec.finish(vec![("env".into(), id.to_string())])
}

/// A byte-level damage: flip bits, overwrite a run, truncate, or insert.
#[derive(Clone, Debug)]
enum Damage {
    Flip(usize, u8),
    Overwrite(usize, Vec<u8>),
    Truncate(usize),
    Insert(usize, Vec<u8>),
}

fn damage() -> impl Strategy<Value = Vec<Damage>> {
    let one = prop_oneof![
        (any::<usize>(), 1u8..=255).prop_map(|(i, b)| Damage::Flip(i, b)),
        (
            any::<usize>(),
            proptest::collection::vec(any::<u8>(), 1..64)
        )
            .prop_map(|(i, v)| Damage::Overwrite(i, v)),
        any::<usize>().prop_map(Damage::Truncate),
        (
            any::<usize>(),
            proptest::collection::vec(any::<u8>(), 1..64)
        )
            .prop_map(|(i, v)| Damage::Insert(i, v)),
    ];
    proptest::collection::vec(one, 1..4)
}

fn apply(bytes: &[u8], damages: &[Damage]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    for d in damages {
        if b.is_empty() {
            break;
        }
        match d {
            Damage::Flip(i, x) => {
                let i = i % b.len();
                b[i] ^= x;
            }
            Damage::Overwrite(i, v) => {
                let i = i % b.len();
                for (k, x) in v.iter().enumerate() {
                    if i + k < b.len() {
                        b[i + k] = *x;
                    }
                }
            }
            Damage::Truncate(i) => b.truncate(i % b.len()),
            Damage::Insert(i, v) => {
                let i = i % b.len();
                b.splice(i..i, v.iter().copied());
            }
        }
    }
    b
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn a_damaged_native_dataset_is_read_or_refused_never_a_panic(d in damage()) {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.prcd");
        native::write(&rollout(300), &good, Existing::Refuse).unwrap();
        let bad = dir.path().join("bad.prcd");
        std::fs::write(&bad, apply(&std::fs::read(&good).unwrap(), &d)).unwrap();
        if let Ok(view) = NativeDataset::open(&bad) {
            // Whatever opened must be consistent enough to convert.
            let data = view.to_dataset();
            prop_assert_eq!(data.observations.len(), data.len * data.obs_dim);
        }
        let _ = read_any(&bad);
    }

    #[test]
    fn a_damaged_model_file_is_read_or_refused_never_a_panic(d in damage()) {
        let dir = tempfile::tempdir().unwrap();
        let spec = MlpSpec::new(14, &[8, 8], 1, Hidden::Relu, Output::Tanh);
        let good = dir.path().join("good.safetensors");
        MlpFile {
            kind: ModelKind::RewardModel,
            env: "hopper-v5".into(),
            obs_dim: 11,
            act_dim: 3,
            params: (0..spec.num_params()).map(|i| i as f32 * 1e-3).collect(),
            spec,
        }
        .save(&good, Existing::Refuse)
        .unwrap();
        let bad = dir.path().join("bad.safetensors");
        std::fs::write(&bad, apply(&std::fs::read(&good).unwrap(), &d)).unwrap();
        let _ = TensorFile::load(&bad);
        if let Ok(m) = MlpFile::load(&bad, ModelKind::RewardModel, "hopper-v5".parse().unwrap()) {
            prop_assert_eq!(m.params.len(), m.spec.num_params());
            prop_assert_eq!((m.spec.input, m.spec.output), (14, 1));
        }
    }

    #[test]
    fn a_minari_directory_with_damaged_metadata_is_read_or_refused_never_a_panic(d in damage()) {
        let dir = tempfile::tempdir().unwrap();
        let minari = dir.path().join("m-v0");
        prc_common::data::minari::write(&rollout(200), "hopper-v5".parse().unwrap(), &minari, Existing::Refuse)
            .unwrap();
        let meta = minari.join("data/metadata.json");
        std::fs::write(&meta, apply(&std::fs::read(&meta).unwrap(), &d)).unwrap();
        match read_any(&minari) {
            Ok(data) => {
                prop_assert_eq!(data.len, 200);
                prop_assert_eq!(data.metadata_value("env"), Some("hopper-v5"));
            }
            Err(e) => prop_assert!(e.to_string().contains("metadata.json"), "{}", e),
        }
    }

    #[test]
    fn d4rl_files_of_the_wrong_shape_type_or_values_are_refused_never_a_panic(
        rows in 0usize..40,
        obs_cols in 0usize..14,
        act_cols in 0usize..5,
        reward_rows in 0usize..40,
        flag_rows in 0usize..40,
        omit in 0usize..6,
        poison in proptest::option::of((0usize..40, prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(1e30f32)])),
        flags_as_float in any::<bool>(),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.hdf5");
        {
            let f = hdf5::File::create(&path).unwrap();
            let matrix = |name: &str, r: usize, c: usize| {
                let mut v = vec![0.1f32; r * c];
                if let Some((i, x)) = poison && i < v.len() {
                    v[i] = x;
                }
                f.new_dataset::<f32>().shape((r, c)).create(name).unwrap().write_raw(&v).unwrap();
            };
            if omit != 0 { matrix("observations", rows, obs_cols); }
            if omit != 1 { matrix("actions", rows, act_cols); }
            if omit != 2 {
                f.new_dataset::<f32>().shape(reward_rows).create("rewards").unwrap()
                    .write_raw(&vec![1.0f32; reward_rows]).unwrap();
            }
            for (k, name) in [(3, "terminals"), (4, "timeouts")] {
                if omit == k { continue; }
                if flags_as_float {
                    f.new_dataset::<f32>().shape(flag_rows).create(name).unwrap()
                        .write_raw(&vec![0.5f32; flag_rows]).unwrap();
                } else {
                    f.new_dataset::<bool>().shape(flag_rows).create(name).unwrap()
                        .write_raw(&vec![false; flag_rows]).unwrap();
                }
            }
        }
        match D4rlDataset::read(&path) {
            Ok(d) => {
                prop_assert_eq!(d.observations.len(), d.len * d.obs_dim);
                prop_assert_eq!(d.actions.len(), d.len * d.act_dim);
                prop_assert!(d.observations.iter().chain(&d.actions).chain(&d.rewards).all(|x| x.is_finite()));
            }
            Err(e) => prop_assert!(e.to_string().contains("x.hdf5"), "{}", e),
        }
    }
}
