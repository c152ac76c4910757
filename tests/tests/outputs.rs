//! Directory outputs through the real binaries: `--force` replaces only a directory prc made (its
//! `.prc-output` marker), never one that is, holds or lies inside an input, never `.`, `..` or a user's
//! own directory; a file inside an input directory is an input; what is replaced is replaced whole.
//! Every refusal exits 2, names the path and the input, and leaves the whole test directory as it was
//! (compared by content, hidden files included).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use prc_tests::{bin, learner_ok, stderr, tree as contents};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn learner_in(cwd: &Path, args: &[&str]) -> Output {
    Command::new(bin("prc-learner"))
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

/// Runs `prc-learner args` in `cwd`; asserts exit 2, that stderr names each of `mentions`, and that
/// nothing under `root` changed.
fn refused(root: &Path, cwd: &Path, args: &[&str], mentions: &[&str]) -> String {
    let before = contents(root);
    let out = learner_in(cwd, args);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
    for m in mentions {
        assert!(err.contains(m), "{args:?}: the message names {m:?}: {err}");
    }
    assert!(!err.contains("panicked"), "{args:?}: {err}");
    assert_eq!(
        before,
        contents(root),
        "{args:?} changed {}",
        root.display()
    );
    err
}

struct Inputs {
    dir: tempfile::TempDir,
    /// `DIR/in/`: the dataset, its preferences, a Minari copy of it, and a user's own file.
    inputs: PathBuf,
    data: PathBuf,
    prefs: PathBuf,
    minari: PathBuf,
}

fn inputs() -> Inputs {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    std::fs::create_dir(&inputs).unwrap();
    let data = inputs.join("d.hdf5");
    prc_tests::rollout("hopper-v5", 2000, 1, &data);
    let prefs = inputs.join("p.json");
    learner_ok(&["prefs", "build", "--dataset", s(&data), "--out", s(&prefs)]);
    let minari = inputs.join("mds");
    learner_ok(&[
        "dataset",
        "export",
        s(&data),
        "--format",
        "minari",
        "--out",
        s(&minari),
    ]);
    std::fs::write(inputs.join("notes.txt"), "a user's own file").unwrap();
    std::fs::create_dir(inputs.join("sub")).unwrap();
    std::fs::write(inputs.join("sub/more.txt"), "and another").unwrap();
    Inputs {
        dir,
        inputs,
        data,
        prefs,
        minari,
    }
}

fn pretrain_args<'a>(i: &'a Inputs, out: &'a str) -> Vec<&'a str> {
    vec![
        "pretrain",
        "--dataset",
        s(&i.data),
        "--prefs",
        s(&i.prefs),
        "--out-dir",
        out,
        "--reward-steps",
        "20",
        "--bc-steps",
        "20",
        "--force",
    ]
}

#[test]
fn force_never_deletes_inputs_or_a_directory_prc_did_not_make() {
    let i = inputs();
    let root = i.dir.path();
    let export = |out: &str| {
        vec![
            "dataset",
            "export",
            s(&i.data),
            "--format",
            "minari",
            "--out",
            out,
            "--force",
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>()
    };
    let refused_export = |cwd: &Path, out: &str, mentions: &[&str]| {
        let a = export(out);
        let a: Vec<&str> = a.iter().map(String::as_str).collect();
        refused(root, cwd, &a, mentions)
    };

    // The folder that holds the inputs, as an absolute path, as `.` and as `..`.
    refused_export(
        root,
        s(&i.inputs),
        &[s(&i.inputs), "holds the input", s(&i.data)],
    );
    refused_export(&i.inputs, ".", &["holds the input"]);
    refused_export(&i.inputs.join("sub"), "..", &["holds the input"]);
    refused(
        root,
        root,
        &pretrain_args(&i, s(&i.inputs)),
        &[s(&i.inputs), "holds the input"],
    );
    // `.` and its parents are never replaced, even where they hold no input.
    let elsewhere = root.join("elsewhere");
    std::fs::create_dir_all(elsewhere.join("deeper")).unwrap();
    std::fs::write(elsewhere.join("keep.txt"), "x").unwrap();
    refused_export(
        &elsewhere,
        ".",
        &["the current directory or one of its parents"],
    );
    refused_export(
        &elsewhere.join("deeper"),
        "..",
        &["the current directory or one of its parents"],
    );
    // Inside an input directory: the Minari dataset's own files and folders are that input.
    let m = &i.minari;
    refused(
        root,
        root,
        &[
            "dataset",
            "export",
            s(m),
            "--format",
            "minari",
            "--out",
            s(&m.join("data")),
            "--force",
        ],
        &["is inside the input", s(m)],
    );
    refused(
        root,
        root,
        &[
            "dataset",
            "import",
            s(m),
            "--out",
            s(&m.join("data/main_data.hdf5")),
            "--force",
        ],
        &["is inside the input", s(m)],
    );
    refused(
        root,
        root,
        &[
            "prefs",
            "build",
            "--dataset",
            s(m),
            "--out",
            s(&m.join("data/metadata.json")),
            "--force",
        ],
        &["is inside the input", s(m)],
    );
    // A user's own directory, not empty, without prc's marker: refused, whole.
    let user = root.join("user");
    std::fs::create_dir(&user).unwrap();
    std::fs::write(user.join("thesis.tex"), "months of work").unwrap();
    refused_export(
        root,
        s(&user),
        &[s(&user), "was not made by prc", "--force"],
    );
    refused(
        root,
        root,
        &pretrain_args(&i, s(&user)),
        &[s(&user), "was not made by prc"],
    );
    // A directory prc made as another kind of output is not replaced by this one.
    let models = root.join("models");
    let pretrain = pretrain_args(&i, s(&models));
    learner_ok(&pretrain);
    assert!(
        std::fs::read_to_string(models.join(".prc-output"))
            .unwrap()
            .starts_with("prc-output step1-models")
    );
    refused_export(
        root,
        s(&models),
        &[s(&models), "step1-models", "minari-dataset"],
    );
}

#[test]
fn force_replaces_prcs_own_directory_whole_and_leaves_the_rest() {
    let i = inputs();
    let root = i.dir.path();
    let models = root.join("models");
    let pretrain = pretrain_args(&i, s(&models));
    learner_ok(&pretrain);
    // A file a user left inside goes with the directory it was put in; everything else stays.
    std::fs::write(models.join("stray"), "x").unwrap();
    let outside: Vec<_> = contents(root)
        .into_iter()
        .filter(|(p, _)| !p.starts_with(&models))
        .collect();
    let first = std::fs::read(models.join("reward_model.safetensors")).unwrap();
    let mut again = pretrain.clone();
    again.extend(["--seed", "7"]);
    learner_ok(&again);
    let after: Vec<_> = contents(root)
        .into_iter()
        .filter(|(p, _)| !p.starts_with(&models))
        .collect();
    assert_eq!(
        outside, after,
        "nothing beside the replaced directory changed"
    );
    assert!(!models.join("stray").exists());
    assert!(models.join("pretrain.json").is_file());
    let second = std::fs::read(models.join("reward_model.safetensors")).unwrap();
    assert_ne!(first, second, "the seed-7 models replaced the seed-0 ones");
    // An empty directory a user made for the output is filled without --force.
    let empty = root.join("empty");
    std::fs::create_dir(&empty).unwrap();
    learner_ok(&[
        "dataset",
        "export",
        s(&i.data),
        "--format",
        "minari",
        "--out",
        s(&empty),
    ]);
    assert!(empty.join("data/main_data.hdf5").is_file());
    // The Minari export prc made is replaced by a second one with --force.
    learner_ok(&[
        "dataset",
        "export",
        s(&i.data),
        "--format",
        "minari",
        "--out",
        s(&i.minari),
        "--force",
    ]);
    assert!(i.minari.join("data/main_data.hdf5").is_file());
    let hidden: Vec<String> = std::fs::read_dir(&i.inputs)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(hidden.is_empty(), "nothing moved aside is left: {hidden:?}");
}
