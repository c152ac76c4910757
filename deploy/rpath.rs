//! Shared build script of every crate with binaries or tests: neither torch-sys nor mujoco-rs records where
//! their shared libraries live, so without an rpath the binaries die at start with "libtorch_cpu.so not found".
use std::path::PathBuf;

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
}
