//! The one-run time loop's two kernels (AVX2 and the baseline, picked at run time by
//! [`super::dispatch::scalar_kernel`]) against each other, bit for bit.

use super::test_common as common;

use super::current::LagLoop;
use super::dispatch::scalar_kernel;
use super::group::finish;
use super::{prepare, Fidelity, Loop, SimOutput};

/// A run through the scalar kernel this CPU picks, or through the baseline one.
fn run(over: &[(&'static str, f64)], fid: Fidelity, force_base: bool) -> SimOutput {
    let inp = common::inputs(common::params(over));
    let (cam, ch, cl) = prepare(&inp, fid).expect("valid inputs");
    let out = match cl {
        Loop::Lag(cl) => finish(scalar_kernel::<LagLoop>(
            &inp, &cam, &ch, cl, None, false, force_base,
        )),
        Loop::Hysteresis(cl) => {
            finish(scalar_kernel(&inp, &cam, &ch, *cl, None, false, force_base))
        }
    };
    out.expect("the run completes")
}

fn bits(out: &SimOutput) -> Vec<u64> {
    let mut s = out.summary.pairs();
    s.retain(|(name, _)| *name != "wall_time_s");
    out.data
        .iter()
        .chain(s.iter().map(|(_, v)| v))
        .map(|x| x.to_bits())
        .collect()
}

#[test]
fn the_scalar_kernels_give_the_same_bits() {
    // Each constant switch of the time loop (plain, the engagement angle, the effect
    // library, the speed-sensor disturbance, the early end) in both fidelities: every
    // output row and summary field of the kernel this CPU picks is the baseline
    // kernel's, bit for bit.
    let cases: [&[(&'static str, f64)]; 5] = [
        &[],
        &[("theta_eng", 0.4)],
        &[
            ("viscous_b", 2e-3),
            ("top_load_k", 3e4),
            ("top_load_preload", 20.0),
            ("top_load_mu_r", 1e-3),
            ("theta_eng", 0.4),
        ],
        &[
            ("speed_dist_amp", 0.5),
            ("speed_dist_per_rev", 3.0),
            ("speed_dist_freq", 7.0),
        ],
        &[("end_after_stop_s", 0.04)],
    ];
    for over in cases {
        let a = run(over, Fidelity::Averaged, false);
        let b = run(over, Fidelity::Averaged, true);
        assert_eq!(a.n_rows, b.n_rows, "{over:?}");
        assert!(bits(&a) == bits(&b), "averaged {over:?}");
        // a switching window of 0.3 s (3e5 steps): rotation, contact and the trigger
        let mut sw: Vec<(&'static str, f64)> = over.to_vec();
        sw.extend([("dt", 1e-6), ("t_end", 0.3)]);
        let a = run(&sw, Fidelity::Switching, false);
        let b = run(&sw, Fidelity::Switching, true);
        assert!(bits(&a) == bits(&b), "switching {over:?}");
    }
}
