//! `label serve` through the real binary and a real browser: headless Chromium driven by Selenium
//! (WebDriver; `tests/python/label_browser.py` in the test venv) labels ten pairs by key presses, with
//! an undo, an "equal" and a skip; the server is stopped and started again and two annotators at once
//! label the last two. The file is checked against what the page was shown. Raw HTTP requests check
//! what the server refuses: requests without its token, paths outside its clips, bad labels.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use prc_common::data::prefs::{Label, PreferenceSet};
use prc_tests::{bin, read_json, run, stderr};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A started `label serve` and the URL it printed.
struct Server {
    child: Child,
    url: String,
    first_lines: String,
}

impl Server {
    fn start(args: &[&str]) -> Server {
        let mut child = Command::new(bin("prc-learner"))
            .args(["label", "serve"])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        let mut first_lines = String::new();
        let url = loop {
            let line = rx
                .recv_timeout(Duration::from_secs(120))
                .expect("label serve printed its URL");
            first_lines += &line;
            first_lines += "\n";
            if let Some(url) = line.strip_prefix("label page: ") {
                break url.to_string();
            }
        };
        // The second line says how far the session is.
        first_lines += &rx.recv_timeout(Duration::from_secs(10)).unwrap();
        Server {
            child,
            url,
            first_lines,
        }
    }

    /// host:port.
    fn addr(&self) -> &str {
        let rest = self.url.strip_prefix("http://").unwrap();
        &rest[..rest.find('/').unwrap()]
    }

    fn token(&self) -> &str {
        self.url.split_once("token=").unwrap().1
    }

    /// SIGINT, as Ctrl-C sends; returns the exit status.
    fn stop(mut self) -> i32 {
        let ok = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
        self.child.wait().unwrap().code().unwrap_or(-1)
    }
}

/// One HTTP/1.1 request; (status, body).
fn http(addr: &str, method: &str, target: &str, body: &str) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "{method} {target} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut out = vec![];
    s.read_to_end(&mut out).unwrap();
    let text = String::from_utf8_lossy(&out);
    let status = text[9..12].parse().unwrap();
    let body = text
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    (status, body)
}

/// Runs the browser on `plan`; the steps it took.
fn browse(dir: &Path, plan: serde_json::Value) -> Vec<serde_json::Value> {
    let path = dir.join("plan.json");
    std::fs::write(&path, plan.to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/label_browser.py");
    let out = Command::new(prc_tests::python())
        .arg(&script)
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "the browser run failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn refusals(server: &Server) {
    let (addr, token) = (server.addr(), server.token());
    for target in ["/", "/api/state?annotator=alice", "/clip/0/0.gif"] {
        let (status, body) = http(addr, "GET", target, "");
        assert_eq!(status, 403, "{target}: {body}");
        assert!(body.contains("token"), "{body}");
    }
    let wrong = format!("/?token={}0", &token[1..]);
    assert_eq!(http(addr, "GET", &wrong, "").0, 403);
    let header = format!(
        "GET /api/state?annotator=x HTTP/1.1\r\nHost: {addr}\r\nX-Prc-Token: {token}\r\nConnection: close\r\n\r\n"
    );
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(header.as_bytes()).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    assert!(
        out.starts_with("HTTP/1.1 200"),
        "the token as a header: {out}"
    );
    for path in [
        "/clip/../../etc/passwd",
        "/clip/0/../../../etc/passwd",
        "/clip/0/2.gif",
        "/clip/12/0.gif",
        "/clip/-1/0.gif",
        "/clip/0x1/0.gif",
        "/etc/passwd",
        "/label.json",
    ] {
        let (status, body) = http(addr, "GET", &format!("{path}?token={token}"), "");
        assert_eq!(status, 404, "{path}: {body}");
    }
    let answer = |annotator: &str, body: &str| {
        http(
            addr,
            "POST",
            &format!("/api/answer?token={token}&annotator={annotator}"),
            body,
        )
    };
    for (body, says) in [
        (
            r#"{"query": 0, "choice": "maybe"}"#,
            r#"choice \"maybe\": expected first, second, equal or skip"#,
        ),
        (r#"{"query": 0, "choice": 1}"#, "the body: expected"),
        (r#"{"query": 0}"#, "the body: expected"),
        ("not json", "the body: expected"),
    ] {
        let (status, reply) = answer("probe", body);
        assert_eq!(status, 400, "{body}: {reply}");
        assert!(reply.contains(says), "{body}: {reply}");
    }
    let (status, reply) = answer("probe", r#"{"query": 0, "choice": "first"}"#);
    assert_eq!(status, 409, "{reply}");
    assert!(
        reply.contains("pair 0 is not the pair shown to probe (shown: none)"),
        "{reply}"
    );
    let (status, reply) = answer("no/such", r#"{"query": 0, "choice": "first"}"#);
    assert_eq!(status, 400, "{reply}");
    let (status, reply) = http(
        addr,
        "POST",
        &format!("/api/undo?token={token}&annotator=probe"),
        "",
    );
    assert_eq!(status, 409, "{reply}");
    assert!(reply.contains("probe has no answer to undo"), "{reply}");
}

#[test]
fn people_label_pairs_in_a_browser_and_a_restarted_server_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data_path = d.join("d.hdf5");
    prc_tests::rollout("hopper-v5", 3000, 3, &data_path);
    let labels = d.join("labels.json");
    let args = [
        "--dataset",
        s(&data_path),
        "--pairs",
        "12",
        "--out",
        s(&labels),
        "--seed",
        "1",
    ];

    let server = Server::start(&args);
    assert!(
        server.first_lines.contains("0 of 12 labels so far"),
        "{}",
        server.first_lines
    );
    refusals(&server);
    // Ten labels by key presses: an equal, an undo (the pair comes back and gets another label), a
    // skip (the pair is not labelled). The annotator id is typed into the page's form.
    let keys = [
        "left", "right", "equal", "left", "undo", "right", "skip", "left", "equal", "right",
        "left", "left", "right",
    ];
    let screenshot = d.join("page.png");
    let steps = browse(
        d,
        serde_json::json!({
            "url": server.url, "windows": ["alice"], "name_form": true,
            "steps": keys.iter().map(|k| serde_json::json!([0, k])).collect::<Vec<_>>(),
            "screenshot": s(&screenshot),
        }),
    );
    assert_eq!(server.stop(), 130, "SIGINT stops the server with 128 + 2");
    let png = std::fs::read(&screenshot).unwrap();
    assert!(png.len() > 10_000 && png.starts_with(b"\x89PNG"));

    // What the page was shown: the undo shows the pair of the answer it took back.
    let before: Vec<usize> = steps
        .iter()
        .map(|s| s["before"].as_u64().unwrap() as usize)
        .collect();
    assert_eq!(before[4], before[3] + 1, "after an answer the next pair");
    assert_eq!(before[5], before[3], "undo shows the undone pair again");
    let answers: Vec<u64> = steps
        .iter()
        .map(|s| s["answers"].as_u64().unwrap())
        .collect();
    assert_eq!(answers, [1, 2, 3, 4, 3, 4, 5, 6, 7, 8, 9, 10, 11]);
    let expected: Vec<(usize, Label)> = (0..keys.len())
        .filter(|&i| !matches!(keys[i], "undo" | "skip") && i != 3)
        .map(|i| {
            let label = match keys[i] {
                "left" => Label::First,
                "right" => Label::Second,
                _ => Label::Equal,
            };
            (before[i], label)
        })
        .collect();
    assert_eq!(expected.len(), 10);

    let session = read_json(d.join("labels.session.json"));
    let pool: Vec<(u32, u32)> = session["pool"]
        .as_array()
        .unwrap()
        .iter()
        .map(|q| {
            (
                q["first"].as_u64().unwrap() as u32,
                q["second"].as_u64().unwrap() as u32,
            )
        })
        .collect();
    assert_eq!(pool.len(), 12);
    let read = |path: &Path| -> PreferenceSet {
        let set: PreferenceSet = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
        set.validate().unwrap();
        set
    };
    let data = prc_common::data::read_any(&data_path).unwrap();
    let set = read(&labels);
    assert_eq!(set.format_version, 2);
    assert_eq!(
        (set.dataset_hash.as_str(), set.dataset_len),
        (data.content_hash().as_str(), data.len)
    );
    set.validate_episodes(&data.terminals, &data.timeouts)
        .unwrap();
    assert_eq!(
        set.pairs,
        expected.iter().map(|&(q, _)| pool[q]).collect::<Vec<_>>()
    );
    assert_eq!(
        set.labels,
        expected.iter().map(|&(_, l)| l).collect::<Vec<_>>()
    );
    assert!(!set.pairs.contains(&pool[before[6]]), "the skipped pair");
    assert_eq!(set.annotators, Some(vec!["alice".to_string(); 10]));
    let times = set.labelled_at.clone().unwrap();
    assert!(
        times
            .iter()
            .all(|t| t.len() == 20 && t.ends_with('Z') && t.as_bytes()[10] == b'T'),
        "{times:?}"
    );
    assert_eq!(set.probabilities, None);

    // Another --pairs is another session: refused, and nothing is changed.
    let before_bytes = std::fs::read(&labels).unwrap();
    let mut other = args.to_vec();
    other[3] = "13";
    let o = run("prc-learner", &[&["label", "serve"], &other[..]].concat());
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("made with other settings: labels wanted (session: 12; now 13)"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(&labels).unwrap(), before_bytes);

    // Started again: it goes on. Two annotators at once are shown different pairs; the session
    // ends at its twelfth label.
    let server = Server::start(&args);
    assert!(
        server.first_lines.contains("10 of 12 labels so far"),
        "{}",
        server.first_lines
    );
    let steps = browse(
        d,
        serde_json::json!({
            "url": server.url, "windows": ["alice", "bob"],
            "steps": [[0, "left"], [1, "equal"]], "screenshot": null,
        }),
    );
    assert_eq!(server.stop(), 130);
    let (a, b) = (
        steps[0]["before"].as_u64().unwrap() as usize,
        steps[1]["before"].as_u64().unwrap() as usize,
    );
    assert_ne!(a, b, "two annotators at once are shown different pairs");
    assert!(
        steps[1]["after"].is_null(),
        "the session is done: {steps:?}"
    );
    let set = read(&labels);
    assert_eq!(set.pairs.len(), 12);
    assert_eq!(&set.pairs[10..], &[pool[a], pool[b]]);
    assert_eq!(&set.labels[10..], &[Label::First, Label::Equal]);
    assert_eq!(
        &set.annotators.unwrap()[9..],
        &["alice".to_string(), "alice".into(), "bob".into()]
    );
    let mut distinct = set.pairs.clone();
    distinct.sort();
    distinct.dedup();
    assert_eq!(distinct.len(), 12, "no pair labelled twice");

    // An --out that is not a session's file is refused.
    let stray = d.join("stray.json");
    std::fs::write(&stray, "{}").unwrap();
    let mut stray_args = args.to_vec();
    stray_args[5] = s(&stray);
    let o = run(
        "prc-learner",
        &[&["label", "serve"], &stray_args[..]].concat(),
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("is not a labelling session's file"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read(&stray).unwrap(), b"{}");
}

/// The state an annotator is shown, over the API.
fn state(server: &Server, annotator: &str) -> serde_json::Value {
    let (status, body) = http(
        server.addr(),
        "GET",
        &format!("/api/state?token={}&annotator={annotator}", server.token()),
        "",
    );
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

fn answer(server: &Server, annotator: &str, query: u64, choice: &str) -> serde_json::Value {
    let (status, body) = http(
        server.addr(),
        "POST",
        &format!("/api/answer?token={}&annotator={annotator}", server.token()),
        &format!(r#"{{"query": {query}, "choice": "{choice}"}}"#),
    );
    assert_eq!(status, 200, "{body}");
    serde_json::from_str(&body).unwrap()
}

#[test]
fn the_disagreement_rule_asks_the_pairs_an_ensemble_fitted_to_the_labels_disagrees_on_most() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data_path = d.join("d.hdf5");
    prc_tests::rollout("hopper-v5", 3000, 4, &data_path);
    let data = prc_common::data::read_any(&data_path).unwrap();
    let labels = d.join("labels.json");
    let server = Server::start(&[
        "--dataset",
        s(&data_path),
        "--pairs",
        "15",
        "--pool-factor",
        "4",
        "--query",
        "disagreement",
        "--ensemble",
        "2",
        "--out",
        s(&labels),
    ]);
    // Until the first fit (10 labels) the pool's order; labels by the true reward of the clips.
    let true_choice = |st: &serde_json::Value| {
        let starts = st["starts"].as_array().unwrap();
        let (a, b) = (
            starts[0].as_u64().unwrap() as usize,
            starts[1].as_u64().unwrap() as usize,
        );
        let ret = |s: usize| data.rewards[s..s + 20].iter().sum::<f64>();
        if ret(a) > ret(b) { "first" } else { "second" }
    };
    let mut st = state(&server, "ann");
    for i in 0..10 {
        assert_eq!(st["query"], i, "{st}");
        assert!(st["disagreement"].is_null());
        st = answer(&server, "ann", i, true_choice(&st));
    }
    // The ensemble is fitted on its own thread: wait for its scores.
    let t0 = std::time::Instant::now();
    let mut fresh = st;
    while fresh["disagreement"].is_null() {
        assert!(t0.elapsed() < Duration::from_secs(300), "no fit: {fresh}");
        std::thread::sleep(Duration::from_millis(200));
        fresh = state(&server, "ann");
    }
    // The pair shown before the fit stays shown; after it, picks go down the disagreement ranking.
    let mut picks = vec![];
    let mut st = fresh;
    for _ in 10..15 {
        let q = st["query"].as_u64().unwrap();
        picks.push((q, st["disagreement"].as_f64().unwrap()));
        assert!(
            st["returns"].is_array()
                && st["returns_from"]
                    .as_str()
                    .unwrap()
                    .contains("2 reward models fitted to 10 labels"),
            "{st}"
        );
        st = answer(&server, "ann", q, true_choice(&st));
    }
    assert!(
        st["done"].as_bool().unwrap() && st["query"].is_null(),
        "{st}"
    );
    assert_eq!(server.stop(), 130);
    let ranked = &picks[1..];
    assert!(
        ranked.windows(2).all(|w| w[0].1 >= w[1].1),
        "picks after the fit by falling disagreement: {picks:?}"
    );
    assert_ne!(
        ranked.iter().map(|p| p.0).collect::<Vec<_>>(),
        vec![11, 12, 13, 14],
        "not the pool's order"
    );
    let set: PreferenceSet = serde_json::from_slice(&std::fs::read(&labels).unwrap()).unwrap();
    assert_eq!(set.pairs.len(), 15);
}

#[test]
fn bad_pools_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data_path = d.join("d.hdf5");
    prc_tests::rollout("hopper-v5", 1000, 5, &data_path);
    let out = d.join("labels.json");
    let queries = d.join("q.json");
    let refused = |extra: &[&str], says: &str| {
        let args = [
            &[
                "label",
                "serve",
                "--dataset",
                s(&data_path),
                "--out",
                s(&out),
            ][..],
            extra,
        ]
        .concat();
        let o = run("prc-learner", &args);
        assert_eq!(o.status.code(), Some(2), "{extra:?}");
        assert!(stderr(&o).contains(says), "{extra:?}: {}", stderr(&o));
        assert!(!out.exists() && !d.join("labels.session.json").exists());
    };
    refused(
        &["--pairs", "0"],
        "--pairs 0: expected a positive number of labels",
    );
    refused(
        &["--pairs", "5", "--clip-len", "900"],
        "holds at most 0 pairs of 900-step clips",
    );
    std::fs::write(
        &queries,
        r#"{"pairs": [[0, 10]], "clip_len": 20, "dataset_hash": "x"}"#,
    )
    .unwrap();
    refused(
        &["--queries", s(&queries)],
        "q.json: made for another dataset (hash x;",
    );
    std::fs::write(&queries, r#"{"pairs": [[0, 990]], "clip_len": 20}"#).unwrap();
    refused(
        &["--queries", s(&queries)],
        "the 20-step clip at 990 of pair 0 is not inside one episode",
    );
    std::fs::write(&queries, r#"{"pairs": [[0, 10]]}"#).unwrap();
    refused(
        &["--queries", s(&queries)],
        "neither clip_len nor clip_lens",
    );
    refused(
        &["--pairs", "5", "--queries", s(&queries)],
        "cannot be used with",
    );
}

#[test]
fn a_given_reward_model_shows_each_clips_learned_return() {
    use prc_common::nets::file::{MlpFile, ModelKind};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data_path = d.join("d.hdf5");
    prc_tests::rollout("hopper-v5", 2000, 6, &data_path);
    let prefs = d.join("prefs.json");
    prc_tests::learner_ok(&[
        "prefs",
        "build",
        "--dataset",
        s(&data_path),
        "--out",
        s(&prefs),
        "--pairs",
        "300",
    ]);
    prc_tests::learner_ok(&[
        "pretrain",
        "--dataset",
        s(&data_path),
        "--prefs",
        s(&prefs),
        "--out-dir",
        s(&d.join("m")),
        "--reward-steps",
        "100",
        "--bc-steps",
        "20",
    ]);
    let model_path = d.join("m/reward_model.safetensors");
    let server = Server::start(&[
        "--dataset",
        s(&data_path),
        "--pairs",
        "4",
        "--reward-model",
        s(&model_path),
        "--out",
        s(&d.join("labels.json")),
    ]);
    let st = state(&server, "ann");
    assert_eq!(server.stop(), 130);
    assert!(
        st["returns_from"]
            .as_str()
            .unwrap()
            .starts_with("reward model "),
        "{st}"
    );
    // Σ û over each clip, recomputed here.
    let data = prc_common::data::read_any(&data_path).unwrap();
    let env = "hopper-v5".parse().unwrap();
    let m = MlpFile::load(&model_path, ModelKind::RewardModel, env).unwrap();
    let mut net = prc_common::nets::inference::MlpForward::new(&m.spec, 20);
    net.load_flat(&m.params).unwrap();
    for side in 0..2 {
        let start = st["starts"][side].as_u64().unwrap() as usize;
        let rows: Vec<f32> = (start..start + 20)
            .flat_map(|i| {
                data.observation(i)
                    .iter()
                    .chain(data.action(i))
                    .map(|&x| x as f32)
                    .collect::<Vec<_>>()
            })
            .collect();
        let sum: f64 = net.forward(&rows, 20).iter().map(|&u| u as f64).sum();
        let shown = st["returns"][side].as_f64().unwrap();
        assert_eq!(shown, sum, "clip {side}");
    }
}
