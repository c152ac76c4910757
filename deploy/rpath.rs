//! Shared build script of every crate with binaries or tests: neither torch-sys nor mujoco-rs records where
//! their shared libraries live, so without an rpath the binaries die at start with "libtorch_cpu.so not found".
//! For the two programs it also records their revision (`PRC_REVISION`: the git commit, `-dirty` when
//! their sources (the three crates, the workspace manifest and lock, this script) differ from it,
//! `unknown` outside a git checkout), which every result names.
use std::path::{Path, PathBuf};
use std::process::Command;

fn git(root: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(root)
        .args(args)
        .output()
        .ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let manifest =
        PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let deps = manifest
        .parent()
        .expect("crates live one level below the workspace root")
        .join(".deps");
    for lib in ["libtorch/torch/lib", "mujoco/lib"] {
        let dir = deps.join(lib);
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
    println!("cargo:rerun-if-changed=../deploy/rpath.rs");
    // Only the two programs name their revision: the libraries and tests below them are not rebuilt
    // for a new commit.
    let package = std::env::var("CARGO_PKG_NAME").unwrap_or_default();
    if package != "prc-learner" && package != "prc-actor" {
        return;
    }
    let root = manifest.parent().expect("the workspace root");
    // What the programs are built from: their crates, the workspace's manifest and lock, this script.
    let sources = [
        "common",
        "learner",
        "actor",
        "Cargo.toml",
        "Cargo.lock",
        "deploy/rpath.rs",
    ];
    let revision = match git(root, &["rev-parse", "HEAD"]) {
        Some(commit) if !commit.is_empty() => {
            let mut status = vec!["status", "--porcelain", "--untracked-files=no", "--"];
            status.extend(sources);
            let dirty = git(root, &status).is_none_or(|s| !s.is_empty());
            format!("{commit}{}", if dirty { "-dirty" } else { "" })
        }
        _ => "unknown".to_string(),
    };
    println!("cargo:rustc-env=PRC_REVISION={revision}");
    // A new commit, a staged change or an edited source changes the revision.
    for watched in [".git/HEAD", ".git/index", ".git/refs"]
        .iter()
        .chain(&sources)
    {
        let path = root.join(watched);
        if path.exists() {
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
}
