//! SIGINT/SIGTERM as a flag, for the single-threaded offline loop (the actor-learner run has the
//! supervisor's tokio handlers). Scoped: the previous dispositions come back when the guard drops, so
//! what runs after it in the same process (a pipeline's next stage) sees signals as before.

use std::sync::atomic::{AtomicI32, Ordering};

/// The signal that arrived while a guard was installed (0: none).
static RECEIVED: AtomicI32 = AtomicI32::new(0);

extern "C" fn on_signal(signal: libc::c_int) {
    // An atomic store is async-signal-safe; everything else happens in the loop that polls it.
    RECEIVED.store(signal, Ordering::Relaxed);
}

pub struct StopOnSignal {
    previous: [(libc::c_int, libc::sigaction); 2],
}

impl StopOnSignal {
    pub fn install() -> std::io::Result<Self> {
        RECEIVED.store(0, Ordering::Relaxed);
        let mut previous = [(libc::SIGINT, empty()), (libc::SIGTERM, empty())];
        for (signal, old) in &mut previous {
            let mut action = empty();
            action.sa_sigaction = on_signal as *const () as libc::sighandler_t;
            // SAFETY: installs a handler that only stores to an atomic; `old` receives the previous
            // action, which `drop` puts back.
            if unsafe { libc::sigaction(*signal, &action, old) } != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
        Ok(StopOnSignal { previous })
    }

    /// The name of the signal that asked to stop, if one did.
    pub fn requested(&self) -> Option<&'static str> {
        match RECEIVED.load(Ordering::Relaxed) {
            0 => None,
            libc::SIGINT => Some("SIGINT"),
            _ => Some("SIGTERM"),
        }
    }
}

impl Drop for StopOnSignal {
    fn drop(&mut self) {
        for (signal, old) in &self.previous {
            // SAFETY: restores the action `install` saved.
            unsafe { libc::sigaction(*signal, old, std::ptr::null_mut()) };
        }
    }
}

fn empty() -> libc::sigaction {
    // SAFETY: sigaction is plain data; all-zero is "default action, empty mask, no flags".
    unsafe { std::mem::zeroed() }
}
