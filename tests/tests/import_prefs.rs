//! `prefs import` through the real binary: Uni-RLHF label sets written by real numpy (`pickle.dump` of
//! the arrays, in the test venv) and a Mini-Uni-RLHF CSV export, over a D4RL-layout rollout; each
//! mapped clip checked by its observations; step 1 trained on the imported labels.

use std::path::Path;

use prc_tests::{learner_ok, read_json, run, stderr};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `d4rl.qlearning_dataset`'s rows, as its loop makes them: every row i < N − 1 that is not a timeout.
fn qlearning(d: &prc_common::data::D4rlDataset) -> Vec<usize> {
    (0..d.len - 1).filter(|&i| !d.timeouts[i]).collect()
}

/// Segment starts in qlearning numbering whose `len` steps stay inside one episode of the raw data,
/// every `stride`-th one.
fn segments(d: &prc_common::data::D4rlDataset, len: usize, stride: usize) -> Vec<usize> {
    let rows = qlearning(d);
    (0..rows.len() - len)
        .filter(|&q| {
            let (a, b) = (rows[q], rows[q + len - 1]);
            b - a == len - 1 && (a..b).all(|i| !d.terminals[i] && !d.timeouts[i])
        })
        .step_by(stride)
        .collect()
}

/// Writes `arrays` (name → (numpy dtype, values)) as pickles with the test venv's numpy.
fn pickle_arrays(dir: &Path, arrays: &[(String, &str, serde_json::Value)]) {
    let spec = dir.join("arrays.json");
    let list: Vec<serde_json::Value> = arrays
        .iter()
        .map(|(name, dtype, values)| serde_json::json!([s(&dir.join(name)), dtype, values]))
        .collect();
    std::fs::write(&spec, serde_json::to_vec(&list).unwrap()).unwrap();
    let script = "import json, pickle, sys\nimport numpy as np\n\
        for path, dtype, values in json.load(open(sys.argv[1])):\n\
        \x20   with open(path, 'wb') as f:\n\
        \x20       pickle.dump(np.array(values, dtype=dtype), f)\n";
    let out = std::process::Command::new(prc_tests::python())
        .args(["-c", script, s(&spec)])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn uni_rlhf_and_mini_uni_rlhf_labels_import_onto_the_dataset_they_label() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data_path = d.join("d.hdf5");
    prc_tests::rollout("hopper-v5", 6000, 3, &data_path);
    let data = prc_common::data::read_any(&data_path).unwrap();
    let rows = qlearning(&data);
    let len = 8;
    let starts = segments(&data, len, 3);
    assert!(starts.len() > 200, "{} segments", starts.len());
    // Pairs of segments, labelled by their true rewards (0: the first better, 1: the second), every
    // fifth one "equal" (-1).
    let n = starts.len() / 2;
    let (q1, q2): (Vec<usize>, Vec<usize>) = (starts[..n].to_vec(), starts[n..2 * n].to_vec());
    let sum = |q: usize| (0..len).map(|t| data.rewards[rows[q + t]]).sum::<f64>();
    let labels: Vec<i64> = (0..n)
        .map(|k| {
            if k % 5 == 4 {
                -1
            } else if sum(q1[k]) >= sum(q2[k]) {
                0
            } else {
                1
            }
        })
        .collect();

    // A crowd-sourced set as Uni-RLHF ships it (int64, numpy's own pickles).
    let crowd = d.join("hopper_human_labels");
    std::fs::create_dir(&crowd).unwrap();
    let suffix = format!("_domain_mujoco_env_hopper-test_num_{n}_len_{len}_0123abcd.pkl");
    pickle_arrays(
        &crowd,
        &[
            (
                format!("human_label{suffix}"),
                "int64",
                labels.clone().into(),
            ),
            (format!("indices_1{suffix}"), "int64", serde_json::json!(q1)),
            (format!("indices_2{suffix}"), "int64", serde_json::json!(q2)),
        ],
    );
    let out = d.join("crowd.json");
    let text = learner_ok(&[
        "prefs",
        "import",
        "--format",
        "uni-rlhf",
        "--from",
        s(&crowd),
        "--dataset",
        s(&data_path),
        "--out",
        s(&out),
    ]);
    assert!(
        text.contains(&format!("wrote {n} pairs of {len}-step clips")),
        "{text}"
    );
    assert!(
        text.contains("agree with the dataset's true reward on 100.0 %"),
        "{text}"
    );
    let set = read_json(&out);
    assert_eq!(set["clip_len"], len);
    assert_eq!(set["pairs"].as_array().unwrap().len(), n);
    assert!(
        set.get("probabilities").is_none()
            && set["source"].as_str().unwrap().starts_with("uni-rlhf")
    );
    // Each mapped clip is the segment it was in qlearning's numbering: the same observations, row by row.
    for k in [0, 1, n / 2, n - 1] {
        for (j, q) in [(0, q1[k]), (1, q2[k])] {
            let raw = set["pairs"][k][j].as_u64().unwrap() as usize;
            for t in 0..len {
                assert_eq!(
                    data.observation(raw + t),
                    data.observation(rows[q + t]),
                    "pair {k}"
                );
            }
        }
        let expect = match labels[k] {
            0 => serde_json::json!(1),
            1 => serde_json::json!(0),
            _ => serde_json::json!("equal"),
        };
        assert_eq!(set["labels"][k], expect, "pair {k}");
    }

    // The scripted twin: float64 one-hot rows and int32 indices give the same set.
    let scripted = d.join("hopper_fake_labels");
    std::fs::create_dir(&scripted).unwrap();
    let rows_2: Vec<[f64; 2]> = labels
        .iter()
        .map(|&l| match l {
            0 => [1.0, 0.0],
            1 => [0.0, 1.0],
            _ => [0.5, 0.5],
        })
        .collect();
    pickle_arrays(
        &scripted,
        &[
            (
                format!("fake_label{suffix}"),
                "float64",
                serde_json::json!(rows_2),
            ),
            (format!("indices_1{suffix}"), "int32", serde_json::json!(q1)),
            (format!("indices_2{suffix}"), "int32", serde_json::json!(q2)),
        ],
    );
    let out2 = d.join("scripted.json");
    learner_ok(&[
        "prefs",
        "import",
        "--format",
        "uni-rlhf",
        "--from",
        s(&scripted),
        "--dataset",
        s(&data_path),
        "--out",
        s(&out2),
    ]);
    let set2 = read_json(&out2);
    assert_eq!(
        (&set2["pairs"], &set2["labels"]),
        (&set["pairs"], &set["labels"])
    );

    // Step 1 trains on the imported labels.
    learner_ok(&[
        "pretrain",
        "--dataset",
        s(&data_path),
        "--prefs",
        s(&out),
        "--out-dir",
        s(&d.join("m")),
        "--reward-steps",
        "200",
        "--bc-steps",
        "100",
    ]);
    let report = read_json(d.join("m/pretrain.json"));
    assert_eq!(
        report["labels_true_reward_agreement"].as_f64(),
        Some(1.0),
        "{report}"
    );

    // PRC (and every other method) end to end on the imported labels, through the pipeline.
    let pipe = d.join("pipeline");
    learner_ok(
        &[
            &[
                "pipeline",
                "--env",
                "hopper-v5",
                "--dataset",
                s(&data_path),
                "--prefs",
                s(&out),
                "--out-dir",
                s(&pipe),
            ][..],
            prc_tests::TINY_PIPELINE,
        ]
        .concat(),
    );
    let stem = out.file_stem().unwrap().to_str().unwrap();
    let results = read_json(pipe.join(format!("d-labels-{stem}/seed0/results.json")));
    assert_eq!(
        results["labels_true_reward_agreement"].as_f64(),
        Some(1.0),
        "{results}"
    );
    let prc = results["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "prc")
        .unwrap_or_else(|| panic!("no PRC row: {results}"));
    assert!(prc["final_return"].as_f64().unwrap().is_finite(), "{prc}");

    // Labels of another dataset: an index past its rows refuses the file, and nothing is written.
    let far = d.join("far");
    std::fs::create_dir(&far).unwrap();
    let mut q_far = q1.clone();
    q_far[3] = rows.len();
    pickle_arrays(
        &far,
        &[
            (
                format!("human_label{suffix}"),
                "int64",
                labels.clone().into(),
            ),
            (
                format!("indices_1{suffix}"),
                "int64",
                serde_json::json!(q_far),
            ),
            (format!("indices_2{suffix}"), "int64", serde_json::json!(q2)),
        ],
    );
    let bad_out = d.join("bad.json");
    // A refused import: its exit status and message, and nothing written.
    let refused = |from: &Path| {
        let o = run(
            "prc-learner",
            &[
                "prefs",
                "import",
                "--format",
                "uni-rlhf",
                "--from",
                s(from),
                "--dataset",
                s(&data_path),
                "--out",
                s(&bad_out),
            ],
        );
        assert_ne!(o.status.code(), Some(0));
        assert!(!bad_out.exists());
        stderr(&o)
    };
    let e = refused(&far);
    assert!(
        e.contains("query 3") && e.contains("another dataset"),
        "{e}"
    );
    // A label other than 0, 1, -1 is named with its query.
    let odd = d.join("odd");
    std::fs::create_dir(&odd).unwrap();
    let mut l_odd = labels.clone();
    l_odd[7] = 2;
    pickle_arrays(
        &odd,
        &[
            (format!("human_label{suffix}"), "int64", l_odd.into()),
            (format!("indices_1{suffix}"), "int64", serde_json::json!(q1)),
            (format!("indices_2{suffix}"), "int64", serde_json::json!(q2)),
        ],
    );
    let e = refused(&odd);
    assert!(e.contains("label 2 of query 7"), "{e}");

    // A Mini-Uni-RLHF export: pandas' unnamed index column, video_info as a Python dict, the chosen
    // option's text; unanswered rows are skipped.
    let csv = d.join("export.csv");
    let mut text = String::from(",video_info,video_url,query_id,task,label,annotated\n");
    for k in 0..10 {
        let (a, b) = (q1[k], q2[k]);
        let choice = ["Left", "Right", "Equal"][(labels[k] + 3) as usize % 3];
        let answered = if k == 9 { 0 } else { 1 };
        text.push_str(&format!(
            "{k},\"{{'start_indices_1': {a}, 'end_indices_1': {}, 'start_indices_2': {b}, 'end_indices_2': {}, 'query_id': 'q{k}'}}\",u,q{k},hopper,{choice},{answered}\n",
            a + len,
            b + len
        ));
    }
    std::fs::write(&csv, text).unwrap();
    let out3 = d.join("mini.json");
    learner_ok(&[
        "prefs",
        "import",
        "--format",
        "mini-uni-rlhf",
        "--from",
        s(&csv),
        "--dataset",
        s(&data_path),
        "--out",
        s(&out3),
    ]);
    let set3 = read_json(&out3);
    assert_eq!(set3["pairs"].as_array().unwrap().len(), 9);
    for k in 0..9 {
        assert_eq!(set3["pairs"][k], set["pairs"][k], "pair {k}");
        assert_eq!(set3["labels"][k], set["labels"][k], "pair {k}");
    }
}
