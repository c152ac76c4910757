//! `evaluate --video`: the episodes rendered offscreen (MuJoCo's renderer on a headless EGL context) into
//! a GIF (always) and an MP4 (H.264, where ffmpeg is installed; deploy/test.sh installs it), one frame
//! at each episode's start and then every k-th step, k = round(1 / (fps · dt)).

use std::path::Path;
use std::process::Command;

use prc_tests::{python, run, stderr};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn evaluate_renders_the_episodes_it_plays_into_a_gif_and_an_mp4() {
    let dir = tempfile::tempdir().unwrap();
    let ppo = dir.path().join("ppo");
    prc_tests::tiny_ppo_run(&ppo, 2);
    let policy = ppo.join("policy.safetensors");
    let gif = dir.path().join("out/hopper.gif");
    let played = prc_tests::evaluate_json(
        &policy,
        &[
            "--episodes",
            "2",
            "--video",
            s(&gif),
            "--width",
            "96",
            "--height",
            "72",
            "--fps",
            "25",
        ],
    );
    // Hopper's dt is 0.008 s: at 25 fps every 5th step is drawn.
    let trace = dir.path().join("t.jsonl");
    prc_tests::evaluate_json(&policy, &["--episodes", "2", "--trace", s(&trace)]);
    let steps: Vec<usize> = std::fs::read_to_string(&trace)
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["rewards"]
                .as_array()
                .unwrap()
                .len()
        })
        .collect();
    let want: usize = steps.iter().map(|n| 1 + n / 5).sum();
    assert_eq!(
        played["video_frames"].as_u64(),
        Some(want as u64),
        "{steps:?}"
    );
    // Pillow reads the GIF: its size, frame count and a frame delay of 4 cs.
    let check = r#"
import sys
from PIL import Image
im = Image.open(sys.argv[1])
n = 0
colours = set()
try:
    while True:
        colours.update(c for _, c in im.convert("RGB").getcolors(1 << 16))
        n += 1
        im.seek(im.tell() + 1)
except EOFError:
    pass
print(im.size[0], im.size[1], n, im.info.get("duration"), len(colours))
"#;
    let out = Command::new(python())
        .args(["-c", check, s(&gif)])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let fields: Vec<u64> = String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(&fields[..4], &[96, 72, want as u64, 40], "{fields:?}");
    assert!(fields[4] > 8, "a frame of sky, floor and body: {fields:?}");

    // MP4: H.264 in yuv420p (what browsers play), padded to even sizes.
    if Command::new("ffprobe").arg("-version").output().is_ok() {
        let mp4 = dir.path().join("hopper.mp4");
        prc_tests::evaluate_json(
            &policy,
            &[
                "--episodes",
                "2",
                "--video",
                s(&mp4),
                "--width",
                "95",
                "--height",
                "72",
            ],
        );
        let probe = Command::new("ffprobe")
            .args(["-v", "error", "-select_streams", "v:0", "-count_frames"])
            .args([
                "-show_entries",
                "stream=codec_name,pix_fmt,width,height,nb_read_frames",
            ])
            .args(["-of", "csv=p=0", s(&mp4)])
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&probe.stdout).trim().to_string();
        assert_eq!(
            text,
            format!("h264,96,72,yuv420p,{want}"),
            "{}",
            String::from_utf8_lossy(&probe.stderr)
        );
    } else {
        eprintln!("warning: ffprobe is not installed; the MP4 was not checked");
    }

    // A format it cannot write is refused before anything is played, and nothing is left.
    let avi = dir.path().join("x.avi");
    let out = run("prc-learner", &["evaluate", s(&policy), "--video", s(&avi)]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains(".mp4 or a .gif"), "{}", stderr(&out));
    assert!(!avi.exists());
    // An existing video is not replaced without --force.
    let out = run("prc-learner", &["evaluate", s(&policy), "--video", s(&gif)]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
}
