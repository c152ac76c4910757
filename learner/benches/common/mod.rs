//! What the learner's benches share.

use std::path::PathBuf;
use std::process::Command;

/// Multiply-accumulates of one MLP forward pass per sample.
pub fn macs(sizes: &[usize]) -> f64 {
    sizes.windows(2).map(|w| (w[0] * w[1]) as f64).sum()
}

/// Builds the release binaries (the benches run the real ones) and returns the workspace root.
pub fn build_release_bins() -> PathBuf {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf();
    let status = Command::new(std::env::var("CARGO").unwrap_or("cargo".into()))
        .args([
            "build",
            "--release",
            "--quiet",
            "--bins",
            "-p",
            "prc-learner",
            "-p",
            "prc-actor",
        ])
        .current_dir(&root)
        .status()
        .unwrap();
    assert!(status.success());
    root
}

/// Calls per second of `step` over `n` calls, after `warmup` calls not timed.
pub fn rate(warmup: usize, n: usize, mut step: impl FnMut()) -> f64 {
    for _ in 0..warmup {
        step();
    }
    let t = std::time::Instant::now();
    for _ in 0..n {
        step();
    }
    n as f64 / t.elapsed().as_secs_f64()
}
