//! SIGINT and SIGTERM, one mechanism for the whole process (installed by `main` before anything else).
//!
//! While a loop that can stop cleanly is running (it holds a [`Graceful`] guard: training, an offline
//! run), the first signal only asks it to stop: it checkpoints, writes its summary and returns, and the
//! commands around it (a pipeline's later stages) see [`requested`] and stop too. Otherwise, or at a
//! second signal, the process removes every output it was still writing (`prc_common::output`) and
//! exits at once with status 128 + the signal's number; spawned actors follow it (they die with their
//! parent). This is what systemd and Slurm's `scancel` (SIGTERM) and a terminal's Ctrl-C (SIGINT) get.

use std::sync::atomic::{AtomicI32, AtomicUsize, Ordering};

/// The first signal that arrived (0: none).
static RECEIVED: AtomicI32 = AtomicI32::new(0);
/// Graceful loops running now.
static GRACEFUL: AtomicUsize = AtomicUsize::new(0);

/// Starts the thread that receives SIGINT and SIGTERM for the process.
pub fn install() -> std::io::Result<()> {
    let mut signals = signal_hook::iterator::Signals::new([libc::SIGINT, libc::SIGTERM])?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                let first = RECEIVED
                    .compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst)
                    .is_ok();
                if first && GRACEFUL.load(Ordering::SeqCst) > 0 {
                    eprintln!(
                        "{}: stopping cleanly (checkpoint, summary); send it again to stop at once",
                        name(signal)
                    );
                    continue;
                }
                prc_common::output::remove_pending();
                match HOW_TO_CONTINUE.get() {
                    Some(how) => eprintln!("{}: stopped; {how}", name(signal)),
                    None => eprintln!("{}: stopped", name(signal)),
                }
                // SAFETY: _exit ends the process without running destructors or atexit handlers (other
                // threads may be inside libraries that such handlers would tear down).
                unsafe { libc::_exit(128 + signal) };
            }
        })?;
    Ok(())
}

/// What the message of an immediate stop adds, set once by a command whose finished work a rerun reuses.
static HOW_TO_CONTINUE: std::sync::OnceLock<&'static str> = std::sync::OnceLock::new();

/// Says how to continue when a signal stops this process at once (outside a clean-stop section).
pub fn on_stop_say(how: &'static str) {
    let _ = HOW_TO_CONTINUE.set(how);
}

fn name(signal: i32) -> &'static str {
    match signal {
        libc::SIGINT => "SIGINT",
        _ => "SIGTERM",
    }
}

/// The name of the signal that asked the process to stop, if one did.
pub fn requested() -> Option<&'static str> {
    match RECEIVED.load(Ordering::SeqCst) {
        0 => None,
        s => Some(name(s)),
    }
}

/// A command that a signal stopped cleanly: its message says where and how to continue; the process
/// exits with 128 + the signal's number.
/// Every command stops this one way (train, offline, pipeline, sweep, dataset generate).
#[derive(Debug)]
pub struct Stopped {
    pub signal: &'static str,
    /// How far it got, when a count says it ("at 1200 of 6000 gradient steps").
    pub at: Option<String>,
    /// What is kept and how to continue.
    pub what: String,
}

impl Stopped {
    pub fn new(signal: &'static str, what: impl Into<String>) -> Stopped {
        Stopped {
            signal,
            at: None,
            what: what.into(),
        }
    }

    pub fn at(mut self, at: String) -> Stopped {
        self.at = Some(at);
        self
    }
}

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.at {
            Some(at) => write!(f, "stopped by {} {at}: {}", self.signal, self.what),
            None => write!(f, "stopped by {}: {}", self.signal, self.what),
        }
    }
}

impl std::error::Error for Stopped {}

impl Stopped {
    /// 130 for SIGINT, 143 for SIGTERM.
    pub fn exit_code(&self) -> u8 {
        128 + if self.signal == "SIGINT" {
            libc::SIGINT
        } else {
            libc::SIGTERM
        } as u8
    }
}

/// Held by a loop that polls [`requested`] and stops cleanly: while one is held, a first signal asks
/// instead of ending the process.
pub struct Graceful(());

impl Graceful {
    pub fn enter() -> Graceful {
        GRACEFUL.fetch_add(1, Ordering::SeqCst);
        Graceful(())
    }
}

impl Drop for Graceful {
    fn drop(&mut self) {
        GRACEFUL.fetch_sub(1, Ordering::SeqCst);
    }
}
