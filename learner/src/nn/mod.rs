//! Native training of the learner's small networks (f32, no libtorch): at the paper's sizes (3 × 64
//! layers, batch 256) libtorch spends most of an update dispatching a few hundred small operations; here
//! an update is a fixed sequence of register-blocked matrix products ([`gemm`]) and fused element-wise
//! loops over preallocated buffers ([`mlp`], [`adam`]).

pub mod adam;
pub mod gemm;
pub mod init;
pub mod math;
pub mod mlp;
pub mod pair;

pub use adam::FlatAdam;
pub use init::InitRng;
pub use mlp::{Mlp, ParamGrads, Tape};

/// Flushes subnormal f32 results to zero (and reads subnormal inputs as zero) on this thread until
/// dropped. Adam's moments of parameters whose gradient is zero (a dead ReLU unit) decay geometrically
/// through the subnormal range, and every operation on a subnormal takes a microcode assist: measured on
/// a SAC update, 0.98 ms with subnormals against 0.80 ms without. The values concerned are below
/// 1.2e-38, far under anything an update resolves.
pub struct FlushSubnormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

impl FlushSubnormals {
    /// MXCSR's flush-to-zero (bit 15) and denormals-are-zero (bit 6) flags.
    #[cfg(target_arch = "x86_64")]
    const FLAGS: u32 = 0x8040;

    pub fn on() -> FlushSubnormals {
        #[cfg(target_arch = "x86_64")]
        {
            let saved = mxcsr();
            set_mxcsr(saved | Self::FLAGS);
            FlushSubnormals { saved }
        }
        #[cfg(not(target_arch = "x86_64"))]
        FlushSubnormals {}
    }
}

impl Drop for FlushSubnormals {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        set_mxcsr(self.saved);
    }
}

#[cfg(target_arch = "x86_64")]
fn mxcsr() -> u32 {
    let mut value: u32 = 0;
    // SAFETY: stmxcsr stores the 32-bit MXCSR register to the given address, a live local.
    unsafe { std::arch::asm!("stmxcsr [{0}]", in(reg) &mut value, options(nostack)) };
    value
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(value: u32) {
    // SAFETY: ldmxcsr loads MXCSR from a live local; the values set are valid control words (saved
    // ones, or a saved one with the two flush flags).
    unsafe { std::arch::asm!("ldmxcsr [{0}]", in(reg) &value, options(nostack, readonly)) };
}

/// No MXCSR elsewhere: nothing to read or set.
#[cfg(not(target_arch = "x86_64"))]
fn mxcsr() -> u32 {
    0
}

#[cfg(not(target_arch = "x86_64"))]
fn set_mxcsr(_: u32) {}
