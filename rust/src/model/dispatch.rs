//! Run-time CPU dispatch of the lockstep kernels and of the one-run time loop.
//!
//! The wheel is built for the x86-64 baseline (SSE2), so that it loads on any CPU. The
//! lockstep step [`run_lanes`] is therefore compiled three times here: inside functions
//! with `#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]` and with
//! `#[target_feature(enable = "avx2,fma")]`, where the array operations of [`LaneF64`]
//! vectorise to 512-bit and 256-bit instructions, and once for the baseline. [`kernel`]
//! picks one when it is called, from `is_x86_feature_detected!` ([`isa`]), capped by the
//! environment variable [`ISA_ENV`]. All compile the same source with no fused
//! multiply-adds (Rust never contracts `a * b + c`), so which one runs changes no bit of
//! a result; `force_base` runs the baseline one on any CPU, and the cap runs any of the
//! three, which is how the tests check that.
//!
//! Which loop takes AVX-512 is measured, not assumed ([`LaneLoop::AVX512`]): on AMD Zen 4
//! the switching (hysteresis) lanes ran 1.24x and 1.65x faster with it than with AVX2
//! (two series), the averaged lanes no faster (+4 % / -11 %, within the noise), so only
//! the former take it.
//!
//! The one-run time loop ([`super::time_loop::run`]) is compiled for AVX2 and for the
//! baseline ([`scalar_kernel`]). Its two-wide [`crate::transforms::Pair`] lanes stay
//! 128-bit, but the AVX2 kernel takes the three-operand VEX forms: callgrind counted 294
//! instructions a switching dual-axis step there against 480 in the baseline one, which
//! spends the difference on register copies and on the spills of two-operand code. An
//! AVX-512 build of it was no faster on Zen 4 (session 21; -20 % for the averaged loop
//! in session 25, about the noise), and is not kept.
//!
//! [`kernel`] also turns the runs' two run-time switches (the engagement-angle torque
//! path, the speed-sensor disturbance) into the const generics `ENG` and `DIST` of the
//! step, so each of the four combinations is its own monomorphised kernel.

use super::current::CurrentLoop;
use super::lanes::{run_lanes, Forks, LaneLoop, LaneRun};
use super::time_loop::{by_switches as scalar_by_switches, Fork, Ran};
use super::{RunInputs, SimOutput};
use crate::error::CoreResult;
use crate::tables::{CamProfile, Characteristic};

/// The lockstep scalar: eight f64 lanes, simba's `AutoF64x8` (an array of f64 with
/// lane-wise operations). Not `WideF64x4`: the `wide` crate picks its instructions when
/// it is compiled (SSE2 halves in a baseline wheel, whatever the CPU), while the array
/// operations are vectorised inside each kernel for the instruction set that kernel is
/// compiled for, 256-bit in the AVX2 kernel. Eight rather than four: a step is one long
/// dependency chain, and two registers per value give the processor two independent
/// chains to overlap (measured: 64 averaged runs 1.5x faster than the scalar path with
/// four lanes, 2.3x with eight).
pub type LaneF64 = simba::simd::AutoF64x8;

/// Runs per lockstep group.
pub const LANES: usize = 8;

/// The instruction sets a kernel is compiled for, in increasing order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub(crate) enum Isa {
    /// The x86-64 baseline (SSE2), or whatever the target's baseline is elsewhere.
    Base,
    /// AVX2 with FMA.
    Avx2,
    /// AVX-512F and AVX-512VL, with AVX2 and FMA.
    Avx512,
}

impl Isa {
    /// The name [`lane_isa`] reports and [`ISA_ENV`] takes.
    fn name(self) -> &'static str {
        match self {
            Isa::Base => "sse2",
            Isa::Avx2 => "avx2+fma",
            Isa::Avx512 => "avx512",
        }
    }
}

/// The environment variable that caps the instruction set of the kernels: `sse2`,
/// `avx2+fma` (or `avx2`) or `avx512`. Read once, at the first kernel call. A cap above
/// what the CPU has changes nothing; an unknown value is ignored. For benchmarks and for
/// the tests that check every kernel gives the same bits; results never depend on it.
pub const ISA_ENV: &str = "CAPPER_TUNE_ISA";

/// The best instruction set this CPU has (`is_x86_feature_detected!`).
fn detected() -> Isa {
    #[cfg(target_arch = "x86_64")]
    {
        use std::is_x86_feature_detected as has;
        if has!("avx2") && has!("fma") {
            if has!("avx512f") && has!("avx512vl") {
                return Isa::Avx512;
            }
            return Isa::Avx2;
        }
    }
    Isa::Base
}

/// The instruction set the kernels run with: [`detected`], capped by [`ISA_ENV`].
pub(crate) fn isa() -> Isa {
    static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
    *ISA.get_or_init(|| {
        let cap = match std::env::var(ISA_ENV).as_deref() {
            Ok("sse2") => Isa::Base,
            Ok("avx2" | "avx2+fma") => Isa::Avx2,
            _ => Isa::Avx512,
        };
        detected().min(cap)
    })
}

/// The best instruction set the kernels run with on this CPU: "avx512", "avx2+fma" or
/// "sse2" (chosen at run time, capped by [`ISA_ENV`]; the wheel is built for the
/// baseline). "avx512" is the switching lockstep kernel's; the other kernels take AVX2
/// there ([`LaneLoop::AVX512`], [`scalar_kernel`]).
pub fn lane_isa() -> &'static str {
    isa().name()
}

/// Declares a kernel, never inlined so that each is compiled for its own instruction set:
/// `=> lanes`, the lockstep step [`run_lanes`] over [`LaneF64`]; `=> scalar`, the one-run
/// time loop; with the attributes given (the instruction set's `target_feature`, the
/// docs). The body is the same source in every kernel, which is what keeps their results
/// the same bits.
macro_rules! kernel {
    ($(#[$a:meta])* unsafe fn $name:ident => $kind:ident) => { kernel!(@$kind [$(#[$a])*] [unsafe] $name); };
    ($(#[$a:meta])* fn $name:ident => $kind:ident) => { kernel!(@$kind [$(#[$a])*] [] $name); };
    (@lanes [$($a:tt)*] [$($u:tt)*] $name:ident) => {
        $($a)*
        #[inline(never)]
        $($u)* fn $name<L: LaneLoop<LaneF64>, const ENG: bool, const DIST: bool, const FX: bool>(
            runs: Vec<LaneRun<'_, L::Scalar>>,
            resume: Option<&Fork<L::Scalar>>,
            forks: Option<&mut Forks<L::Scalar>>,
        ) -> Vec<CoreResult<SimOutput>> {
            run_lanes::<LaneF64, L, ENG, DIST, FX>(runs, resume, forks)
        }
    };
    (@scalar [$($a:tt)*] [$($u:tt)*] $name:ident) => {
        $($a)*
        #[inline(never)]
        $($u)* fn $name<L: CurrentLoop>(
            inp: &RunInputs,
            cam: &CamProfile,
            charac: &Characteristic,
            cl: L,
            resume: Option<&Fork<L>>,
            fork: bool,
        ) -> CoreResult<Ran<L>> {
            scalar_by_switches(inp, cam, charac, cl, resume, fork)
        }
    };
}

kernel! {
    /// The kernel compiled for AVX2 and FMA. FMA being available changes nothing in the
    /// results: Rust never contracts a multiply and an add, and the step calls no fused
    /// multiply-add, so the lanes stay bit for bit the scalar runs.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn kernel_avx2 => lanes
}

kernel! {
    /// The kernel compiled for AVX-512 (F and VL) with AVX2 and FMA: the eight lanes of
    /// [`LaneF64`] fit one 512-bit register. As in [`kernel_avx2`], no fused multiply-add
    /// is taken, so the results are the baseline kernel's bit for bit.
    ///
    /// # Safety
    /// The CPU must have AVX-512F, AVX-512VL, AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
    unsafe fn kernel_avx512 => lanes
}

kernel! {
    /// The kernel for the baseline instruction set (SSE2 on x86-64).
    fn kernel_base => lanes
}

/// `f::<.., ENG, DIST, FX>(args)` for the run-time switches `(path, dist)` (`path`:
/// [`PATH_PLAIN`], [`PATH_ENG`] or [`PATH_FX`]): one call per combination, so the match
/// picks a monomorphised function.
macro_rules! by_switches {
    ($path:expr, $dist:expr, $f:ident::<$($g:ty),*>($($a:expr),*)) => {
        match ($path, $dist) {
            ($crate::model::dispatch::PATH_PLAIN, false) => $f::<$($g,)* false, false, false>($($a),*),
            ($crate::model::dispatch::PATH_PLAIN, true) => $f::<$($g,)* false, true, false>($($a),*),
            ($crate::model::dispatch::PATH_ENG, false) => $f::<$($g,)* true, false, false>($($a),*),
            ($crate::model::dispatch::PATH_ENG, true) => $f::<$($g,)* true, true, false>($($a),*),
            (_, false) => $f::<$($g,)* true, false, true>($($a),*),
            (_, true) => $f::<$($g,)* true, true, true>($($a),*),
        }
    };
}

/// The resistant-torque path of a lockstep chunk ([`super::lanes::LaneKey`]): alpha
/// f(theta_wrap) alone.
pub(crate) const PATH_PLAIN: u8 = 0;
/// alpha f(theta_wrap - theta_eng): an engagement angle, no effect.
pub(crate) const PATH_ENG: u8 = 1;
/// The general path: the effect library (axial force, spindle effect torques), the
/// torque-constant scale.
pub(crate) const PATH_FX: u8 = 2;
pub(crate) use by_switches;

/// The lockstep kernel for this CPU (`force_base`: the baseline one whatever the CPU),
/// for the runs' [`LaneKey`] switches `path` and `dist`; `resume` and `forks` as
/// [`run_lanes`] takes them.
pub(crate) fn kernel<L: LaneLoop<LaneF64>>(
    runs: Vec<LaneRun<'_, L::Scalar>>,
    resume: Option<&Fork<L::Scalar>>,
    forks: Option<&mut Forks<L::Scalar>>,
    (path, dist): (u8, bool),
    force_base: bool,
) -> Vec<CoreResult<SimOutput>> {
    let level = match (force_base, L::AVX512) {
        (true, _) => Isa::Base,
        (false, true) => isa(),
        (false, false) => isa().min(Isa::Avx2),
    };
    #[cfg(target_arch = "x86_64")]
    match level {
        // SAFETY: `isa` found AVX-512F/VL, AVX2 and FMA on this CPU.
        Isa::Avx512 => {
            return unsafe { by_switches!(path, dist, kernel_avx512::<L>(runs, resume, forks)) }
        }
        // SAFETY: `isa` found AVX2 and FMA on this CPU.
        Isa::Avx2 => {
            return unsafe { by_switches!(path, dist, kernel_avx2::<L>(runs, resume, forks)) }
        }
        Isa::Base => {}
    }
    let _ = level;
    by_switches!(path, dist, kernel_base::<L>(runs, resume, forks))
}

kernel! {
    /// The one-run time loop compiled for AVX2 and FMA (see [`kernel_avx2`]: no fused
    /// multiply-add is taken, so the results are the baseline kernel's bit for bit).
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn scalar_avx2 => scalar
}

kernel! {
    /// The one-run time loop for the baseline instruction set.
    fn scalar_base => scalar
}

/// The one-run time loop for this CPU (`force_base`: the baseline one whatever the CPU);
/// the arguments as [`super::time_loop::run`] takes them.
pub(crate) fn scalar_kernel<L: CurrentLoop>(
    inp: &RunInputs,
    cam: &CamProfile,
    charac: &Characteristic,
    cl: L,
    resume: Option<&Fork<L>>,
    fork: bool,
    force_base: bool,
) -> CoreResult<Ran<L>> {
    // Not AVX-512: no faster than AVX2 on Zen 4 (benches/bench_core.py, sessions 21, 25).
    let level = if force_base {
        Isa::Base
    } else {
        isa().min(Isa::Avx2)
    };
    #[cfg(target_arch = "x86_64")]
    match level {
        // SAFETY: `isa` found AVX2 and FMA on this CPU.
        Isa::Avx2 | Isa::Avx512 => {
            return unsafe { scalar_avx2(inp, cam, charac, cl, resume, fork) }
        }
        Isa::Base => {}
    }
    let _ = level;
    scalar_base(inp, cam, charac, cl, resume, fork)
}
