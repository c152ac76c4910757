//! The native memory-mapped dataset file: a lossless round trip with HDF5, slices read in place, and
//! every kind of damage (truncation, flipped bits, foreign bytes, NaN) an error naming the file.

use prc_common::DataError;
use prc_common::data::{D4rlDataset, NativeDataset, native, read_any, record_episodes};
use prc_common::env::{Env, EnvId};
use prc_common::output::Existing;
use prc_common::rng::ChaCha12Rng;
use rand::{Rng, SeedableRng};

fn rollout(steps: usize, seed: u64) -> D4rlDataset {
    let id: EnvId = "hopper-v5".parse().unwrap();
    let mut env = Env::new(id, seed).unwrap();
    let mut rng = ChaCha12Rng::seed_from_u64(seed);
    let rec = record_episodes(&mut env, steps, |_, a| {
        a.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
        -2.0
    })
    .unwrap();
    rec.finish(vec![("env".into(), id.to_string())])
}

#[test]
fn native_round_trip_is_exact_and_read_in_place() {
    let dir = tempfile::tempdir().unwrap();
    let data = rollout(3000, 1);
    let path = dir.path().join("d.prcd");
    native::write(&data, &path, Existing::Refuse).unwrap();
    assert!(native::is_native(&path));
    let view = NativeDataset::open(&path).unwrap();
    assert_eq!((view.len(), view.obs_dim(), view.act_dim()), (3000, 11, 3));
    assert_eq!(view.observations(), &data.observations[..]);
    assert_eq!(view.rewards(), &data.rewards[..]);
    assert_eq!(view.terminals(), &data.terminals[..]);
    assert_eq!(view.metadata_value("env"), Some("hopper-v5"));
    // In place: the slices point into the mapping, not into a copy.
    let map = view.mapped_bytes().as_ptr_range();
    for ptr in [
        view.observations().as_ptr() as *const u8,
        view.rewards().as_ptr() as *const u8,
    ] {
        assert!(map.contains(&ptr), "slice outside the mapping");
    }
    assert_eq!(
        view.mapped_bytes().len() as u64,
        std::fs::metadata(&path).unwrap().len()
    );
    let back = view.to_dataset();
    assert_eq!(back, data);
    assert_eq!(back.content_hash(), data.content_hash());

    // HDF5 → native → HDF5 keeps the content hash (float32 storage in HDF5 is what the hash sees).
    let h5 = dir.path().join("d.hdf5");
    data.write(&h5, Existing::Refuse).unwrap();
    let from_h5 = read_any(&h5).unwrap();
    let p2 = dir.path().join("d2.prcd");
    native::write(&from_h5, &p2, Existing::Refuse).unwrap();
    assert_eq!(read_any(&p2).unwrap(), from_h5);
    assert_eq!(read_any(&p2).unwrap().content_hash(), data.content_hash());
}

#[test]
fn damaged_native_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = rollout(500, 2);
    let path = dir.path().join("d.prcd");
    native::write(&data, &path, Existing::Refuse).unwrap();
    let bytes = std::fs::read(&path).unwrap();

    let truncated = dir.path().join("truncated.prcd");
    std::fs::write(&truncated, &bytes[..bytes.len() - 100]).unwrap();
    let e = NativeDataset::open(&truncated).err().unwrap();
    assert!(matches!(e, DataError::Corrupt { .. }), "{e}");
    assert!(
        e.to_string().contains("truncated.prcd") && e.to_string().contains("truncated"),
        "{e}"
    );

    let flipped = dir.path().join("flipped.prcd");
    let mut b = bytes.clone();
    let mid = b.len() / 2;
    b[mid] ^= 0x10;
    std::fs::write(&flipped, &b).unwrap();
    let e = NativeDataset::open(&flipped).err().unwrap();
    assert!(
        e.to_string().contains("flipped.prcd") && e.to_string().contains("checksum"),
        "{e}"
    );

    let header_only = dir.path().join("header.prcd");
    std::fs::write(&header_only, &bytes[..40]).unwrap();
    assert!(NativeDataset::open(&header_only).is_err());

    let foreign = dir.path().join("foreign.prcd");
    std::fs::write(&foreign, vec![7u8; 4096]).unwrap();
    let e = NativeDataset::open(&foreign).err().unwrap();
    assert!(matches!(e, DataError::Layout { .. }), "{e}");

    let mut nan = data.clone();
    nan.rewards[123] = f64::NAN;
    let nan_path = dir.path().join("nan.prcd");
    native::write(&nan, &nan_path, Existing::Refuse).unwrap();
    let e = NativeDataset::open(&nan_path).err().unwrap();
    assert!(
        matches!(&e, DataError::NonFinite { key, row: 123, .. } if key == "rewards"),
        "{e}"
    );

    let missing = dir.path().join("missing.prcd");
    let e = read_any(&missing).err().unwrap();
    assert!(e.to_string().contains("missing.prcd"), "{e}");
}
