//! D4RL-layout HDF5: write our own rollouts, read them back, verify them against the env they were made in
//! (match) and against the other variant (mismatch); bad files are errors naming the file and the key.

use prc_common::output::Existing;
use std::path::Path;

use prc_common::DataError;
use prc_common::data::{D4rlDataset, Tolerances, record_episodes, verify};
use prc_common::env::{Env, EnvId};
use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};

/// Uniform-random actions mixed with a slow sinusoid, so that episodes both fall and walk a little.
fn rollout(name: &str, steps: usize, seed: u64) -> D4rlDataset {
    let id: EnvId = name.parse().unwrap();
    let mut env = Env::new(id, seed).unwrap();
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let mut t = 0usize;
    let rec = record_episodes(&mut env, steps, |_, a| {
        t += 1;
        for (k, x) in a.iter_mut().enumerate() {
            *x = 0.5 * (0.05 * t as f64 * (k + 1) as f64).sin() + rng.random_range(-0.5..0.5);
        }
        -1.0
    })
    .unwrap();
    rec.finish(vec![("env".into(), id.to_string())])
}

fn write_read(data: &D4rlDataset, dir: &Path, name: &str) -> D4rlDataset {
    let path = dir.join(name);
    data.write(&path, Existing::Refuse).unwrap();
    D4rlDataset::read(&path).unwrap()
}

#[test]
fn own_rollouts_round_trip_and_verify_against_their_env() {
    let dir = tempfile::tempdir().unwrap();
    for name in [
        "hopper-v5",
        "walker2d-v5",
        "halfcheetah-v5",
        "hopper-d4rl",
        "walker2d-d4rl",
    ] {
        let data = rollout(name, 3000, 1);
        let back = write_read(&data, dir.path(), &format!("{name}.hdf5"));
        assert_eq!(back.len, 3000);
        assert_eq!(back.float_bits, 32);
        assert_eq!(back.metadata_value("env"), Some(name));
        assert_eq!(back.terminals, data.terminals);
        assert_eq!(back.timeouts, data.timeouts);
        for (a, b) in back.observations.iter().zip(&data.observations) {
            assert_eq!(*a, *b as f32 as f64, "stored as float32");
        }
        let report = verify(&back, name.parse().unwrap(), Tolerances::FLOAT32).unwrap();
        eprintln!(
            "{name}: max obs err {:.3e} (row {}, el {}), reward err {:.3e}, state-obs err {:.3e}, term mismatches {}",
            report.max_obs_error.error,
            report.max_obs_error.row,
            report.max_obs_error.index,
            report.max_reward_error.error,
            report.max_state_obs_error.error,
            report.termination_mismatches
        );
        assert!(report.matches, "{name} against itself: {report:#?}");
        assert_eq!(report.obs_compared, 3000);
        // Replaying the unrounded float64 record is exact up to summation order.
        let exact = verify(&data, name.parse().unwrap(), Tolerances::FLOAT64).unwrap();
        assert!(
            exact.matches && exact.max_obs_error.error < 1e-9,
            "{name} f64: {:?}",
            exact.max_obs_error
        );
    }
}

#[test]
fn verify_detects_the_other_variant() {
    let dir = tempfile::tempdir().unwrap();
    // Hopper: same physics, but v5 pays no alive bonus on the terminating step.
    let data = write_read(&rollout("hopper-v5", 3000, 2), dir.path(), "h.hdf5");
    let report = verify(&data, "hopper-d4rl".parse().unwrap(), Tolerances::FLOAT32).unwrap();
    let episodes_terminated = data.terminals.iter().filter(|&&t| t).count();
    assert!(!report.matches);
    assert_eq!(
        report.reward_mismatches, episodes_terminated,
        "exactly the terminating steps differ"
    );
    assert!((report.max_reward_error.error - 1.0).abs() < 1e-3);
    // Walker: right-foot friction 1.9 vs 0.9 changes the dynamics.
    let data = write_read(&rollout("walker2d-v5", 3000, 3), dir.path(), "w.hdf5");
    let report = verify(&data, "walker2d-d4rl".parse().unwrap(), Tolerances::FLOAT32).unwrap();
    eprintln!(
        "walker2d-v5 data vs walker2d-d4rl: {} obs mismatches, max {:?}",
        report.obs_mismatches, report.max_obs_error
    );
    assert!(!report.matches && report.obs_mismatches > 0);
    // Wrong dims: a hopper dataset cannot be verified against a walker.
    assert!(verify(&data, "hopper-v5".parse().unwrap(), Tolerances::FLOAT32).is_err());
}

fn write_raw(path: &Path, f: impl FnOnce(&hdf5::File)) {
    let file = hdf5::File::create(path).unwrap();
    f(&file);
}

#[test]
fn bad_files_are_errors_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("not.hdf5");
    std::fs::write(&p, b"definitely not hdf5").unwrap();
    let err = D4rlDataset::read(&p).unwrap_err();
    assert!(
        matches!(err, DataError::Unreadable { .. }) && err.to_string().contains("not.hdf5"),
        "{err}"
    );
    assert!(matches!(
        D4rlDataset::read(&dir.path().join("missing.hdf5")),
        Err(DataError::Unreadable { .. })
    ));

    let p = dir.path().join("no_actions.hdf5");
    write_raw(&p, |f| {
        f.new_dataset::<f32>()
            .shape((4, 11))
            .create("observations")
            .unwrap()
            .write_raw(&[0f32; 44][..])
            .unwrap();
    });
    let err = D4rlDataset::read(&p).unwrap_err();
    assert!(err.to_string().contains("'actions' is missing"), "{err}");

    let p = dir.path().join("short_rewards.hdf5");
    write_raw(&p, |f| {
        f.new_dataset::<f32>()
            .shape((4, 11))
            .create("observations")
            .unwrap()
            .write_raw(&[0f32; 44][..])
            .unwrap();
        f.new_dataset::<f32>()
            .shape((4, 3))
            .create("actions")
            .unwrap()
            .write_raw(&[0f32; 12][..])
            .unwrap();
        f.new_dataset::<f32>()
            .shape(3)
            .create("rewards")
            .unwrap()
            .write_raw(&[0f32; 3][..])
            .unwrap();
    });
    let err = D4rlDataset::read(&p).unwrap_err();
    assert!(
        matches!(&err, DataError::Shape { key, .. } if key == "rewards"),
        "{err}"
    );

    let p = dir.path().join("nan.hdf5");
    let mut data = rollout("hopper-v5", 50, 4);
    data.observations[5 * 11 + 2] = f64::NAN;
    data.write(&p, Existing::Refuse).unwrap();
    let err = D4rlDataset::read(&p).unwrap_err();
    assert!(
        matches!(&err, DataError::NonFinite { key, row: 5, .. } if key == "observations"),
        "{err}"
    );

    // A failed write leaves nothing behind, not even its temporary file.
    let err = D4rlDataset::default()
        .write(&dir.path().join("empty.hdf5"), Existing::Refuse)
        .unwrap_err();
    assert!(matches!(err, DataError::Write { .. }));
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(
        !left.iter().any(|n| n.to_string_lossy().contains("empty")),
        "{left:?}"
    );
}

/// A child spawned while a writer had the file open keeps the writer's exclusive `flock` (HDF5 opens
/// without close-on-exec); CI saw every reader then fail with "unable to lock file". Readers and
/// writers must not depend on that lock: here a second open file description holds it throughout.
#[test]
fn a_file_locked_by_another_descriptor_still_reads_and_writes() {
    use std::os::fd::AsRawFd;
    let dir = tempfile::tempdir().unwrap();
    let data = rollout("hopper-v5", 50, 3);
    let path = dir.path().join("locked.hdf5");
    data.write(&path, Existing::Refuse).unwrap();
    let holder = std::fs::File::open(&path).unwrap();
    // SAFETY: flock on a descriptor this test owns; it is released when `holder` drops.
    let rc = unsafe { libc::flock(holder.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    assert_eq!(
        rc,
        0,
        "taking the lock: {}",
        std::io::Error::last_os_error()
    );
    let back = D4rlDataset::read(&path).expect("a locked file must still be readable");
    assert_eq!(back.observations.len(), data.observations.len());
    assert_eq!(back.rewards.len(), data.rewards.len());
    // Rewriting goes through a fresh temporary file and a rename, also past the lock.
    data.write(&path, Existing::Replace).unwrap();
    drop(holder);
}
