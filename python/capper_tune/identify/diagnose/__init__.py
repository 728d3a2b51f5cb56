"""Closing the loop: ``capper-tune diagnose`` (DESIGN.md, "Closing the loop").

1. **Base.** The fit of :mod:`capper_tune.identify.fit` on the reference test (its stored study is
   reused): this is "before". The reference check (:func:`capper_tune.identify.reference_check.reference_check`)
   says how typical the reference sample is of its series, since every prediction carries
   its difference from the others.
2. **Residuals.** Every test is simulated with the base; residuals (simulation minus
   measurement) are formed in time and against the wrap angle for the rotational torque,
   the angle, the speed, the vertical torque and the vertical position, and the torque
   residual is correlated with candidate regressors (speed, its sign, periodic terms in
   the wrap angle, the axial load seen by the measured vertical torque, the time since
   the slowing, the acceleration).
3. **Candidates.** Each effect of the library (:mod:`capper_tune.twin.effects`, model code in
   the Rust core; by default :data:`~capper_tune.identify.diagnose.run.SINGLE_TEST_CANDIDATES`,
   and an effect with the effects it ``requires`` that the model lacks, fitted and accepted
   together: ``top_load_friction`` with ``axial_load``) is fitted *together with the base parameters* on the reference test, in
   its own optuna study, batched through ``simulate_batch``. The loss adds the vertical
   torque to the fit loss, so an effect that couples the axes must also explain the
   vertical channel:
   (angle/2 deg)^2 + (closure-angle RMS/1 deg)^2 + (torque-angle RMS/0.03 Nm)^2
   + (vertical-torque RMS/0.03 Nm)^2 + (torque at the slowing/0.02 Nm)^2.
   The closure enters as the wrap-angle trajectory from the slowing to 50 ms past the
   stop rather than as the stop time, which is ill-conditioned when the head creeps into
   its seat; the torque at the slowing is what the slowing logic's threshold and latency
   show. The study starts with the effect off, then the point *traced from the residuals*
   (:func:`initial_guess`: linear least squares of the measured torque on alpha f and the
   effect's own signature; for the axial load the force read off the vertical torque),
   then Sobol scans (the effect's own parameters around the current and the
   nominal base, then everything), then CMA-ES from the best point. With
   ``slowing_latency`` the slowing torque is pinned to the value set on the controller (a
   latency and a lower threshold are the same thing on one test; only the set threshold
   plus the latency carries over to another speed). ``data_driven_term`` is a sparse
   regression (scikit-learn LassoCV) of the reference test's torque residual on features
   of the measured signals, after which the base parameters are refitted around it.
4. **Evidence.** A candidate is scored on the tests it was *not* fitted on: evidence =
   1 - (1 + L_cand) / (1 + L_null), the relative drop of the typical held-out loss, where
   L is the geometric mean of (1 + loss) over the held-out tests, minus 1 (per-test loss
   ratios: no single test far off the scale, or flipping regime, decides). The null is
   the round's best model without a new effect: the current model refitted with the same
   budget, or any candidate's fitted base with its effect switched off, whichever has the
   lower held-out loss, so an optimiser's luck is not counted as evidence. It must also
   win on an information criterion: delta-BIC = BIC(candidate) - BIC(null) from the
   normalised residual vectors of all tests (torque against angle per 5 deg, vertical
   torque and closure angle every 10 ms, the final angle and the torque at the slowing),
   with k the number of fitted parameters. (On the reference test alone some effects
   cannot be told apart from the base parameters: a slowing latency and a higher
   threshold trigger at the same moment.)
5. **Acceptance.** A candidate clears the bar if evidence >= 0.25 *and* delta-BIC <= -10
   ("very strong" on the Kass-Raftery scale); of those, the one with the most evidence is
   accepted. ``data_driven_term`` is the
   fallback for what the library does not name: it is tried in a round only when no named
   effect clears the bar. The search repeats with the accepted effects kept (and
   refitted), up to ``--max-effects``. If nothing clears the bar, the report says "no
   missing effect found".
"""

from __future__ import annotations

from capper_tune._lazy import lazy_exports

_EXPORTS = {
    "ACCEPT_DBIC": "capper_tune.identify.diagnose.scoring",
    "ACCEPT_EVIDENCE": "capper_tune.identify.diagnose.scoring",
    "CandidateResult": "capper_tune.identify.diagnose.scoring",
    "diagnose_command": "capper_tune.identify.diagnose.run",
    "evidence_of": "capper_tune.identify.diagnose.scoring",
    "run_diagnose": "capper_tune.identify.diagnose.run",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
