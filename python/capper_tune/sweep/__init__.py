"""Sweeping capping recipes on the fitted twin: ``capper-tune sweep``.

A sweep spec (TOML, :class:`SweepSpec`) names ranges of recipe parameters, a sampler, a
number of recipes and of Monte Carlo draws per recipe, objectives and a seed.

- **The twin.** The reference test's config with the parameters of the stored ``fit``
  study (``fit-test-N``, run if absent) and the accepted effects of a ``diagnose`` report
  when there is one (:func:`fitted_twin`); or, with ``--twin REPORT.json``, the model of a
  campaign report (``fit --tests`` / ``diagnose --tests``) on the reference test, with no
  fit study (:func:`campaign_twin`).
- **Recipes.** ``grid`` and ``sobol`` (scrambled, scipy.stats.qmc) lay the recipes out in
  advance; ``tpe``, ``nsga2`` and ``random`` ask optuna for them one batch at a time.
- **Draws.** Each recipe runs on the same ``samples`` draws of the sample spread (common
  random numbers, so recipes differ by their settings, not by their luck): alpha ~ normal
  around the fitted alpha with the tester's relative spread (a campaign twin: the fitted
  population N(alpha_mean, alpha_sd), truncated to alpha > 0), the thread-engagement
  angle uniform over one thread turn.
- **Runs.** Batches of about ``batch_runs`` runs go through the core's
  ``simulate_overrides`` without traces, on all local cores or, with ``--scheduler``, as
  tasks of a Dask cluster: the twin's one ``to_core()`` dict and a matrix of the few recipe
  and draw parameters each run overrides (:func:`run_matrix`, the numbers of
  :func:`core_overrides` and :func:`draw_overrides`, which is what ``Config.replace(...)
  .to_core()`` gives), no run dict per run.
- **Early end.** The core ends runs :func:`early_end_s` after the head has settled for
  good (``end_after_stop_s``) instead of simulating the lift after capping; one run per
  batch and :func:`vertical_class` runs the whole cycle and gives the others the peak
  vertical torque, which does not depend on the spindle (:func:`complete_early`). The
  draws of a recipe run their common steps up to contact once (the core's
  ``simulate_overrides`` groups them). Every outcome is bit for bit that of full runs
  (``run_sweep(..., early_end=False)`` runs them all to the end).
- **Checkpoints.** Every finished batch is written as a parquet part in
  ``<out>.parts/<key>/``, ``key`` a hash of the effective spec and the twin. A re-run with
  the same key skips the finished parts; the final parquet is assembled from them.
- **Outputs.** The parquet (one row per run), an optuna study with one trial per recipe
  (multi-objective, all minimised, the outcome statistics over the draws as user attrs, the
  torque window as a constraint), a JSON report (robust best recipes, the Pareto front of
  cycle time against torque error, with the angle spread) and plots.

Objectives (per recipe, over its draws; a run that errors or never stops is a failure):

- ``torque_error_Nm``: mean distance of the closure torque outside the target window
  (0 inside; a failure counts as the distance from 0 Nm, i.e. the window's low end);
- ``cycle_time_s``: mean capping-phase time, rotation start to stop (a failure costs one cam
  revolution);
- ``angle_spread_deg``: standard deviation of the final angle past thread engagement (the
  draw's engagement angle subtracted: a uniform engagement over a turn would otherwise make
  every recipe's spread the same 104 deg); 360 if fewer than two draws stop;
- ``peak_rot_torque_Nm``, ``peak_vert_torque_Nm``: the largest peak over the draws.

Modules: :mod:`.spec` -> :mod:`.twin` -> :mod:`.runs` (run matrices) -> :mod:`.runners`
(local cores, Dask) -> :mod:`.stats` -> :mod:`.trials` (and :mod:`capper_tune.trial_rows`) ->
:mod:`.run` (batches, checkpoints, study) -> :mod:`.report`, :mod:`.plots` ->
:mod:`.command`.
"""

from __future__ import annotations

from capper_tune._lazy import lazy_exports

_EXPORTS = {
    "DEFAULT_SPEC": "capper_tune.sweep.spec",
    "OBJECTIVES": "capper_tune.sweep.spec",
    "OUTCOMES": "capper_tune.sweep.runs",
    "ParamRange": "capper_tune.sweep.spec",
    "RunMatrix": "capper_tune.sweep.runs",
    "SAMPLERS": "capper_tune.sweep.spec",
    "SWEEP_PARAMS": "capper_tune.sweep.spec",
    "SweepResult": "capper_tune.sweep.run",
    "SweepSpec": "capper_tune.sweep.spec",
    "Twin": "capper_tune.sweep.twin",
    "complete_early": "capper_tune.sweep.runs",
    "core_overrides": "capper_tune.sweep.runs",
    "draw_overrides": "capper_tune.sweep.runs",
    "draws": "capper_tune.sweep.runs",
    "early_end_s": "capper_tune.sweep.runs",
    "campaign_twin": "capper_tune.sweep.twin",
    "fitted_twin": "capper_tune.sweep.twin",
    "read_campaign_report": "capper_tune.sweep.twin",
    "load_spec": "capper_tune.sweep.spec",
    "pareto_mask": "capper_tune.sweep.stats",
    "recipe_stats": "capper_tune.sweep.stats",
    "recipe_table": "capper_tune.sweep.runs",
    "model_slowing": "capper_tune.sweep.runs",
    "design": "capper_tune.sweep.runs",
    "run_chunk": "capper_tune.sweep.runs",
    "run_matrix": "capper_tune.sweep.runs",
    "run_sweep": "capper_tune.sweep.run",
    "sweep_command": "capper_tune.sweep.command",
    "sweep_plots": "capper_tune.sweep.plots",
    "sweep_report": "capper_tune.sweep.report",
    "vertical_class": "capper_tune.sweep.runs",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
