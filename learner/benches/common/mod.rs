//! What the learner's benches share: timing, FLOP counts, the CPU's FP32 peak, the JSON result line.
// Each bench uses a part of it.
#![allow(dead_code)]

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

/// One core's FP32 peak, computed from what /proc/cpuinfo says about this CPU, with the computation.
pub struct Peak {
    pub cpu: String,
    /// The kernels' instruction set (`Isa`'s name).
    pub isa: String,
    pub gflops: f64,
    pub how: String,
}

/// FMA width (of the kernels' instruction set) × FMA units per core (from the vendor and family) × 2 FLOP per FMA × the
/// clock /proc/cpuinfo reports (under a hypervisor: the nominal one).
pub fn fp32_peak() -> Peak {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|l| l.split(':').next().map(str::trim) == Some(key))
            .and_then(|l| l.split_once(':'))
            .map(|(_, v)| v.trim().to_string())
            .unwrap_or_default()
    };
    let vendor = field("vendor_id");
    let family: u32 = field("cpu family").parse().unwrap_or(0);
    let mhz: f64 = field("cpu MHz").parse().unwrap_or(0.0);
    // The kernels' instruction set: the widest the CPU has, or a narrower one PRC_NATIVE_ISA asks for.
    use prc_learner::nn::gemm::Isa;
    let (lanes, isa) = match Isa::detect() {
        Isa::Avx512 => (16.0, "avx512f: 16 f32 lanes"),
        Isa::Avx2Fma => (8.0, "avx2+fma: 8 f32 lanes"),
        Isa::Portable => (4.0, "sse: 4 f32 lanes"),
    };
    // Units of that width per core: Intel server cores with AVX-512 (Skylake-SP to Sapphire Rapids,
    // Gold/Platinum) issue two 512-bit FMAs per cycle, AVX2-only Intel cores two 256-bit; AMD Zen 2/3
    // (family 0x17/0x19 without AVX-512) two 256-bit, Zen 4 (0x19 with AVX-512) one 512-bit (as 2 × 256),
    // Zen 5 (0x1a) two 512-bit.
    let (units, unit_why) = match (vendor.as_str(), family, lanes as u32) {
        ("AuthenticAMD", 0x19, 16) => (1.0, "AMD Zen 4: 1 × 512-bit FMA (double-pumped)"),
        ("AuthenticAMD", 0x1a, _) => (2.0, "AMD Zen 5: 2 FMA units"),
        ("AuthenticAMD", _, _) => (2.0, "AMD Zen 2/3: 2 × 256-bit FMA"),
        _ => (2.0, "Intel: 2 FMA units per core"),
    };
    let gflops = lanes * units * 2.0 * mhz / 1e3;
    Peak {
        cpu: prc_common::machine::cpu_model(),
        isa: format!("{:?}", Isa::detect()),
        gflops,
        how: format!(
            "{lanes} lanes ({isa}) × {units} FMA units ({unit_why}) × 2 FLOP × {:.3} GHz (cpu MHz) = {gflops:.1} GFLOP/s",
            mhz / 1e3
        ),
    }
}

/// Prints the bench's one JSON line (what runs and machines are compared by).
pub fn json_line(fields: &[(&str, serde_json::Value)]) {
    let map: serde_json::Map<String, serde_json::Value> = fields
        .iter()
        .map(|(k, v)| (k.to_string(), v.clone()))
        .collect();
    println!("{}", serde_json::Value::Object(map));
}

/// Calls per second of each of `steps`, measured in `rounds` alternating blocks of `n` calls (after one
/// untimed block each), the median block of each: a machine whose speed drifts during the run (turbo,
/// neighbours) then biases neither side.
pub fn interleaved_rates(rounds: usize, n: usize, steps: &mut [&mut dyn FnMut()]) -> Vec<f64> {
    for step in steps.iter_mut() {
        for _ in 0..n {
            step();
        }
    }
    let mut rates = vec![vec![]; steps.len()];
    for _ in 0..rounds {
        for (step, r) in steps.iter_mut().zip(&mut rates) {
            let t = std::time::Instant::now();
            for _ in 0..n {
                step();
            }
            r.push(n as f64 / t.elapsed().as_secs_f64());
        }
    }
    rates
        .into_iter()
        .map(|mut r| {
            r.sort_by(f64::total_cmp);
            r[r.len() / 2]
        })
        .collect()
}
