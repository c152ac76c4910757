//! Shell completions and manual pages, generated from the command line's own definition.

use prc_tests::learner_ok;

#[test]
fn completions_and_manual_pages_cover_every_subcommand_and_flag() {
    let bash = learner_ok(&["completions", "bash"]);
    for word in [
        "prc-learner",
        "pipeline",
        "train",
        "--radius",
        "--config",
        "evaluate",
        "--video",
    ] {
        assert!(bash.contains(word), "{word} not in the bash completions");
    }
    let zsh = learner_ok(&["completions", "zsh"]);
    assert!(
        zsh.starts_with("#compdef prc-learner"),
        "{}",
        &zsh[..80.min(zsh.len())]
    );
    let dir = tempfile::tempdir().unwrap();
    let text = learner_ok(&["man", "--out-dir", dir.path().to_str().unwrap()]);
    assert!(text.contains("manual pages"), "{text}");
    let page = |name: &str| std::fs::read_to_string(dir.path().join(name)).unwrap();
    assert!(
        page("prc-learner.1").starts_with(".ie \\n(.g .ds Aq"),
        "roff"
    );
    let train = page("prc-learner-train.1");
    assert!(
        train.contains(".TH prc-learner-train") && train.contains("radius"),
        "{train}"
    );
    assert!(page("prc-learner-dataset-generate.1").contains("generate"));
}
