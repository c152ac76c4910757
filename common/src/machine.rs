//! What a timing is recorded with: the machine it ran on.

/// The CPU's model name (from /proc/cpuinfo; "unknown" where there is none).
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The machine's memory in bytes (MemTotal of /proc/meminfo), if it can be read.
pub fn memory_bytes() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u64 = text
        .lines()
        .find(|l| l.starts_with("MemTotal:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()?;
    kib.checked_mul(1024)
}

/// Refuses, before anything is allocated, what would need more than half the machine's memory: `what`
/// (a flag and its value) and the estimate `bytes` are named beside the limit.
pub fn check_fits(what: &str, bytes: f64) -> Result<(), String> {
    let total = memory_bytes().unwrap_or(u64::MAX) as f64;
    if bytes > total / 2.0 {
        let gib = |b: f64| b / (1u64 << 30) as f64;
        return Err(format!(
            "{what}: needs about {:.1} GiB; at most half of this machine's {:.1} GiB ({:.1} GiB) is allowed",
            gib(bytes),
            gib(total),
            gib(total / 2.0)
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn what_would_not_fit_is_refused_with_the_figures() {
        let total = super::memory_bytes().expect("/proc/meminfo") as f64;
        assert!(super::check_fits("--x 1", total / 4.0).is_ok());
        let e = super::check_fits("--x 2", total).unwrap_err();
        assert!(
            e.starts_with("--x 2: needs about") && e.contains("GiB"),
            "{e}"
        );
    }
}
