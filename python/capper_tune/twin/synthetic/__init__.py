"""Synthetic test campaigns in the lab formats, made by the project's own model.

:func:`generate_campaign` writes a complete lab folder (the formats of ``lab/README.md``)
whose drive traces are simulations of the project's Rust core, optionally with a planted
effect that the fitting model does not declare, and returns the ground truth (also written
to ``truth.json``, which the loaders ignore). With a known truth, the alignment, the fit and
``diagnose`` can be checked for bias.

How the campaign is made (every random number from one ``numpy.random.Generator(seed)``,
drawn in a fixed order, so a seed gives byte-identical files):

``machine.toml``, ``cam/cam_low.xlsx``, ``cam/cam_high.xlsx``
    Copied byte-for-byte from the template lab folder (default: the bundled one). The cam
    speed and gearing factor of each series are read from its sheet (B2/B3).
``tests.csv``
    ``n_low`` tests of the low series (closure 60 rpm), then ``n_high`` of the high series
    (closure 90 rpm); slowing torque as *set on the machine* = ``slowing_torque_Nm``;
    rotation start 45 deg of cam; the rotational current limit of the data sheet.
``torque_char/sample_A..E.txt``
    Five tester samples: the template lab's fitted characteristic f, scaled by the
    sample's own lot factor (lognormal, :data:`LOT_SPREAD`), shifted by a random onset in
    the first 90 deg, sampled every 0.5 deg until the torque passes 2.6 Nm, with
    :data:`TESTER_NOISE_NM` of noise, 3 decimals; latin-1 text (the header carries a
    degree sign), CRLF, ``;``-separated, decimal commas.
``runs/test_NN.csv``
    The folder is loaded back with :func:`capper_tune.io.load_lab`, so that every run is
    simulated with *the campaign's own* characteristic f (the polynomial the fit will use,
    fitted to the synthetic tester curves) and :func:`capper_tune.twin.config.config_for_test`.
    Per test: alpha = ``alpha_nominal`` x the sample's lot factor (so the truth's alpha is
    relative to that f), the true slowing torque, a random engagement angle
    (:data:`ENGAGEMENT_RANGE_DEG`), the model settings of :data:`TRUE_MODEL_SETTINGS`
    (reference rate limit 3000 rad/s^2 = 28648 rpm/s, speed-sensor disturbance 2.3 rpm at
    2 per revolution, as the real lab shows), the planted effect. The core is run on a
    fine output grid (:data:`FINE_DT_S`) and resampled at 1 kHz: instantaneous channels
    (positions, speeds, speed reference) at the sample instant, drive channels (torques,
    i_q references) as the mean over the preceding 1 ms, as a drive logs them. Then:

    - a random recording trigger: cam angle 0 falls :data:`TRIGGER_RANGE_S` after the
      first sample (a multiple of :data:`FINE_DT_S`, so no interpolation is needed); the
      samples before cam angle 0 hold the idle machine state (the model's state at t = 0);
      the trace lasts one cam cycle + 0.2 s, like the real exports;
    - the drive switch-off of the real machine, as a stall timer: once the head has been
      held for :data:`SWITCH_OFF_DELAY_S` the drive switches the spindle off. The model
      does it itself (``stall_release_s``), so whatever the head does until then (a top
      load that relaxes as the cam lifts can let it slip on) is simulated. The logged
      speed reference then ramps to 0 at the reference rate limit, and when it reaches 0
      the drive is disabled (rotational i_q reference and torque 0);
    - the angle counter is not reset between tests: a random offset
      (:data:`COUNTER_RANGE_DEG`) is added, and the counter is quantised to encoder counts;
    - measurement noise of the real lab's size (:data:`NOISE`, estimated on the real
      traces with a robust second-difference estimator) on the measured channels; the
      command channels (cam reference, speed references) are noise-free as in the real
      files, and every channel is rounded to the decimals of the real files.

    Notes on the disturbance. It is locked to the head angle since the cycle start, with
    one phase for the machine, as in the real lab (its phase against the counter angle
    varies from test to test, against the head angle it does not). The phase is 0 by
    default because the model's disturbance is additive and does not vanish at
    standstill: with sin(phase) != 0 the idle sensor reads a constant speed and the PI
    either winds the i_q reference up against the held head or lets the head creep
    before the rotation start; the real traces read 0 at rest. The model's stiff speed
    loop (K_ps x 100) rejects the sensor disturbance: the head's true speed (the counter)
    carries ~2.3 rpm of it and the measured speed channel only ~0.17 rpm, so an estimator
    that reads the amplitude off the measured speed channel does not find it.

    ``ref vertical speed [count/s]`` is the model's own position-loop output,
    ``vert_kpp (y_ref - y)`` [m/s], converted with the screw lead and the encoder
    resolution; ``ref rotational speed [count/s]`` with the encoder resolution.
``reopen.csv``
    Not a model output (the model has no reopening): the simulated closure torque times a
    relaxation factor (lognormal around :data:`REOPEN_RATIO`), 2 decimals.

:func:`generate_foreign_campaign` (:mod:`capper_tune.twin.synthetic.foreign`) makes the same
campaign with a planted torque form *outside* the effect library, by the plain-Python
reference model.

Command line, for manual inspection::

    python -m capper_tune.twin.synthetic OUT_DIR --effect top_load_friction \
        --param stiffness_N_per_m=6e4 --param mu_r_m=2e-3 --seed 1

(the top load's form before the split: it plants ``axial_load`` and its friction; see
:func:`capper_tune.twin.effects.validate_effects`)
"""

from __future__ import annotations

from capper_tune._lazy import lazy_exports

_EXPORTS = {
    "COUNTER_RANGE_DEG": "capper_tune.twin.synthetic.campaign",
    "ENGAGEMENT_RANGE_DEG": "capper_tune.twin.synthetic.campaign",
    "FINE_DT_S": "capper_tune.twin.synthetic._format",
    "LOT_SPREAD": "capper_tune.twin.synthetic.campaign",
    "NOISE": "capper_tune.twin.synthetic.campaign",
    "SWITCH_OFF_DELAY_S": "capper_tune.twin.synthetic.campaign",
    "TRACE_HEADER": "capper_tune.twin.synthetic._format",
    "TRIGGER_RANGE_S": "capper_tune.twin.synthetic.campaign",
    "TRUE_MODEL_SETTINGS": "capper_tune.twin.synthetic.campaign",
    "generate_campaign": "capper_tune.twin.synthetic.campaign",
    "generate_foreign_campaign": "capper_tune.twin.synthetic.foreign",
    "main": "capper_tune.twin.synthetic.cli",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
