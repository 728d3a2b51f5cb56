"""Fitting the twin to a reference test (seed chapter 6.4): ``capper-tune fit``.

1. Every lab test is aligned (:mod:`capper_tune.identify.align`) and given its own recipe and its
   own detected thread-engagement angle (a per-test nuisance taken from its own data).
2. Settings the traces record directly, the same for every test of the machine, are read
   off the reference trace: the rate limit of the speed reference, the speed sensor's
   error (sensor speed minus counter derivative: amplitude, harmonic, phase) and the
   drive's own speed PI gains (identified from its logged current reference) and when the
   drive switches the spindle off after the stall. The seed
   designed its controller and said the real one differs; the log tells what it is.
3. An optuna study (a Sobol stage, then CMA-ES from its best point) tunes the slowing torque,
   alpha and the engagement-detector offset (a nuisance common to all tests)
   alpha on the reference test with the ``averaged`` fidelity. The loss is a sum of squared
   normalised errors: (final angle / 2 deg)^2 + (closure time / 5 ms)^2 +
   (torque-angle RMS / 0.05 Nm)^2. The final angle and the closure time are what the two
   parameters set (seed 6.4.1); the torque-angle RMS is weighted lower because the base
   model cannot remove its structural part (that is ``diagnose``'s job), and at a higher
   weight it would pull the two parameters away from the events they govern.
4. The best parameters are verified once with ``switching``, and all tests are simulated
   "before" (nominal alpha = 1, the configured slowing torque) and "after" (fitted).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd

from capper_tune.errors import InputError
from capper_tune.identify.cases import (
    LOSS_SCALES,
    Case,
    _alignment,
    case_metrics,
    evaluate,
    fit_loss,
    prepare_cases,
    series_summary,
)
from capper_tune.identify.drive import measured_settings
from capper_tune.identify.metrics import (
    METRICS,
    Events,
    sim_comparison,
)
from capper_tune.identify.reference_check import reference_check, reference_check_text
from capper_tune.io.campaign import Lab, load_lab
from capper_tune.io.fingerprint import TWIN_REFERENCE, reference_digests
from capper_tune.paths import check_output, check_study_name, write_text
from capper_tune.progress import progress_bar
from capper_tune.publish import artifact_dir, loss_metric_name, set_metric_names, share
from capper_tune.studies import TrialCounter, count_trials, open_study, tag_trial
from capper_tune.twin.config import ModelSettings
from capper_tune.twin.sim import DivergedError, simulate

__all__ = ["DEFAULT_TRIALS", "FIT_PARAMS", "fit_command", "run_fit"]



#: name -> (low, high, nominal-is-from-config) search ranges of the fitted parameters
FIT_PARAMS: dict[str, tuple[float, float]] = {
    "slowing_torque_Nm": (0.2, 1.6),
    "alpha": (0.4, 2.5),
    # nuisance: the offset between the engagement detector and the model's onset of f,
    # common to all tests (the final angle moves one-for-one with the engagement angle,
    # so a detector bias would otherwise be absorbed into alpha)
    "engagement_offset_deg": (-30.0, 30.0),
}
DEFAULT_TRIALS = 200
#: the study's metric name (optuna-dashboard shows it instead of "Objective 0")
FIT_METRIC = loss_metric_name("fit", LOSS_SCALES)


def _explore_count(trials: int) -> int:
    """Trials of the global first stage (a scrambled Sobol sequence over the box)."""
    return min(32, max(trials // 3, 1))


def _sampler(seed: int, x0: Mapping[str, float]) -> optuna.samplers.BaseSampler:
    """Second stage: CMA-ES (suits 2-4 continuous parameters) around the best point found."""
    with warnings.catch_warnings():  # x0/sigma0 are deprecated in recent optuna, still honoured
        warnings.simplefilter("ignore")
        # sigma0 is in the search space scaled to [0, 1]: a tenth of each range
        return optuna.samplers.CmaEsSampler(x0=dict(x0), sigma0=0.1, seed=seed, n_startup_trials=0, warn_independent_sampling=False)


def _explorer(seed: int) -> optuna.samplers.BaseSampler:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return optuna.samplers.QMCSampler(qmc_type="sobol", scramble=True, seed=seed, warn_independent_sampling=False)


@dataclass
class FitResult:
    study: optuna.Study
    fitted: dict[str, float]
    nominal: dict[str, float]
    reference: Case
    settings: dict[str, float]
    trials_run: int
    wall_s: float


def run_fit(
    lab: Lab,
    test: int,
    *,
    trials: int = DEFAULT_TRIALS,
    fidelity: str = "averaged",
    storage: str | optuna.storages.BaseStorage | None = None,
    study_name: str | None = None,
    jobs: int = 1,
    seed: int = 0,
    progress: bool = True,
    model: ModelSettings | None = None,
) -> FitResult:
    """Run (or resume) the fit study on one reference test (``storage``: a ``--storage``
    value or an open storage, see :func:`capper_tune.studies.open_study`)."""
    t0 = time.perf_counter()
    name = check_study_name(study_name or f"fit-test-{test}")
    if trials < 1:
        raise InputError("must be >= 1", key="--trials")
    row = lab.plan.row(test)
    tr = lab.trace(test)
    study = open_study(storage, name, _explorer(seed))  # before the slow preparation: a storage that fails, fails first
    al = _alignment(lab, test)
    settings = measured_settings(tr, al, lab.machine, row.current_limit_rot_A)
    model = dataclasses.replace(model or ModelSettings(), **settings)
    ref = prepare_cases(lab, [test], model=model)[0]
    nominal = {"slowing_torque_Nm": ref.config.recipe.slowing_torque_Nm, "alpha": ref.config.cap.alpha, "engagement_offset_deg": 0.0}
    x0 = {k: float(np.clip(nominal[k], *FIT_PARAMS[k])) for k in FIT_PARAMS}
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))[:1]:
        if set(t.params) != set(FIT_PARAMS):
            raise InputError(
                f"stored study '{name}' searched {sorted(t.params)}, this version fits {sorted(FIT_PARAMS)}; "
                "choose another --study name",
                key="--study",
            )
    study.set_user_attr("reference_test", test)
    study.set_user_attr("kind", "fit")
    study.set_user_attr("measured_settings", settings)
    set_metric_names(study, [FIT_METRIC])

    def objective(trial: optuna.Trial) -> float:
        tag_trial(trial)
        ch = {k: trial.suggest_float(k, lo, hi) for k, (lo, hi) in FIT_PARAMS.items()}
        res = simulate(ref.config.replace(**ch), fidelity)
        m = case_metrics(ref, res)
        for k, v in m.items():
            trial.set_user_attr(k, v if math.isfinite(v) else None)
        loss = fit_loss(m)
        # the history plot's readable target: a run that misses an event costs 1e4 per term
        trial.set_user_attr("log10_loss", math.log10(max(loss, 1e-12)))
        return loss

    done = count_trials(study)
    remaining = trials - done
    if remaining > 0:
        # The loss has several basins (alpha, the slowing torque and the engagement offset
        # trade against each other on one test), so a quasi-random global stage comes first,
        # then CMA-ES refines from the best point; the stage follows from the trial count,
        # so a resumed study continues where it stopped.
        bar = progress_bar(total=trials, initial=done, desc=f"fit {name}", unit="trial", enabled=progress)
        try:
            n_explore = _explore_count(trials)
            if done < n_explore:
                study.optimize(objective, n_trials=n_explore - done, n_jobs=jobs, callbacks=[TrialCounter(n_explore, bar)], catch=(DivergedError,))
            done = count_trials(study)
            if done < trials:
                best = study.best_trial.params if done else x0
                study.sampler = _sampler(seed, {k: float(best[k]) for k in FIT_PARAMS})
                study.optimize(objective, n_trials=trials - done, n_jobs=jobs, callbacks=[TrialCounter(trials, bar)], catch=(DivergedError,))
        finally:
            bar.close()
    if count_trials(study) == 0:
        raise InputError("the study has no completed trial", key="--study")
    best = study.best_trial
    fitted = {k: float(best.params[k]) for k in FIT_PARAMS}
    study.set_user_attr("fitted", fitted)
    # What the twin lookup of a sweep needs to rebuild the reference config without
    # aligning the campaign again, and what it was derived from (see
    # capper_tune.sweep.twin.stored_reference).
    study.set_user_attr(TWIN_REFERENCE, {**reference_digests(lab.root), "params": list(FIT_PARAMS), "measured_settings": settings,
                                         "engagement_angle_deg": math.degrees(ref.alignment.engagement_angle_rad)})
    return FitResult(study, fitted, nominal, ref, settings, max(remaining, 0), time.perf_counter() - t0)


def _rows(cases: Sequence[Case], before: Sequence[Mapping[str, float]], after: Sequence[Mapping[str, float]]) -> list[dict[str, Any]]:
    return [
        {"test": c.test, "series": c.series, "engagement_angle_deg": math.degrees(c.alignment.engagement_angle_rad), "before": dict(b), "after": dict(a)}
        for c, b, a in zip(cases, before, after, strict=True)
    ]


def _clean(x: Any) -> Any:
    """JSON-safe: NaN/inf become None."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def _print_table(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Mapping[str, Mapping[str, float]]]) -> None:
    short = {"final_angle_error_deg": "angle[deg]", "closure_time_error_ms": "closure[ms]", "torque_angle_rms_Nm": "tq-ang[Nm]",
             "vertical_position_rms_mm": "vert[mm]", "speed_rms_rpm": "speed[rpm]"}
    head = " test series " + " ".join(f"{short[m]:>21s}" for m in METRICS)
    print(head)
    print("             " + " ".join(f"{'before':>10s} {'after':>10s}" for _ in METRICS))
    for r in rows:
        print(f" {r['test']:4d} {r['series']:>6s} " + " ".join(f"{r['before'][m]:10.3f} {r['after'][m]:10.3f}" for m in METRICS))
    for s, v in summary.items():
        print(f" mean|.| {s:>4s} " + " ".join(f"{v['before'][m]:10.3f} {v['after'][m]:10.3f}" for m in METRICS))


def validation(cases: Sequence[Case], nominal: Mapping[str, float], fitted: Mapping[str, float], fidelity: str = "averaged", extra: Mapping[str, Any] | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per-test before/after metrics and the per-series summary."""
    before = evaluate(cases, nominal, fidelity)
    after = evaluate(cases, {**fitted, **(extra or {})}, fidelity)
    rows = _rows(cases, before, after)
    sb, sa = series_summary(rows, "before"), series_summary(rows, "after")
    return rows, {s: {"before": sb[s], "after": sa[s]} for s in sb}


def fit_plots(cases: Sequence[Case], nominal: Mapping[str, float], fitted: Mapping[str, float], study: optuna.Study, rows: list[dict[str, Any]], ref_test: int, outdir: Path, pitch_mm: float) -> list[Path]:
    """Overlays for the reference and one test of another series, the error table, the
    trials of the study."""
    from capper_tune.plots import plot_error_table, plot_overlay

    outdir.mkdir(parents=True, exist_ok=True)
    paths = []
    ref = next(c for c in cases if c.test == ref_test)
    other = [c for c in cases if c.series != ref.series]
    picks = [ref] + ([other[len(other) // 2]] if other else [])
    for c in picks:
        sims = []
        for label, ch in (("before (nominal)", nominal), ("after (fitted)", fitted)):
            sims.append((label, sim_comparison(simulate(c.config.replace(**ch)))[0]))
        meas = c.measured[0]
        ev = c.measured[1]
        shifted = [(n, _from_contact(_window(f, ev), ev.t_contact_s)) for n, f in sims]
        p = outdir / f"overlay_test_{c.test:02d}.png"
        plot_overlay(_from_contact(_window(meas, ev), ev.t_contact_s), shifted, pitch_mm, p, f"test {c.test} ({c.series}): measured vs simulated")
        paths.append(p)
    p = outdir / "error_table.png"
    plot_error_table(rows, METRICS, p, "simulation - measurement, before and after the fit")
    paths.append(p)
    p = outdir / "trials.png"
    _plot_trials(study, p)
    paths.append(p)
    return paths


def _window(f: pd.DataFrame, ev: Events) -> pd.DataFrame:
    """The capping window of a comparison frame: 50 ms before contact to 100 ms after stop."""
    return f[(f["t_s"] >= ev.t_contact_s - 0.05) & (f["t_s"] <= ev.t_stop_s + 0.1)]


def _from_contact(f: pd.DataFrame, t_contact: float) -> pd.DataFrame:
    g = f.copy()
    g["t_s"] = g["t_s"] - t_contact
    return g


def _plot_trials(study: optuna.Study, path: Path) -> None:
    import matplotlib.pyplot as plt

    from capper_tune.plots import save_figure

    tr = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    x = [t.params["slowing_torque_Nm"] for t in tr]
    y = [t.params["alpha"] for t in tr]
    v = [math.log10(max(t.value, 1e-6)) for t in tr]
    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    sc = axs[0].scatter(x, y, c=v, cmap="viridis_r", s=18)
    b = study.best_trial
    axs[0].plot(b.params["slowing_torque_Nm"], b.params["alpha"], "r*", ms=14, label="best")
    axs[0].set_xlabel("slowing torque [Nm]")
    axs[0].set_ylabel("alpha [-]")
    axs[0].legend()
    fig.colorbar(sc, ax=axs[0], label="log10 loss")
    vals = [t.value for t in tr]
    axs[1].semilogy(range(len(vals)), vals, ".", alpha=0.5, label="trial")
    axs[1].semilogy(range(len(vals)), np.minimum.accumulate(vals), "r-", label="best so far")
    axs[1].set_xlabel("trial")
    axs[1].set_ylabel("loss")
    axs[1].legend()
    fig.suptitle(f"study {study.study_name}")
    save_figure(fig, path)


def fit_command(a: argparse.Namespace) -> int:
    """``capper-tune fit``: study, switching check, validation on all tests, report, plots."""
    lab = load_lab(a.data)
    name = check_study_name(a.study or f"fit-test-{a.test}")
    report_path = check_output(a.report or f"out/{name}/report.json", [lab.root], "--report")
    plots_dir = Path(a.plots or f"out/{name}/plots")
    check_output(plots_dir / "x.png", [lab.root], "--plots")
    artifacts = artifact_dir(a.storage, getattr(a, "artifacts", None))
    check_output(artifacts / "x", [lab.root], "--artifacts")
    lab.plan.row(a.test)
    trials = a.trials if a.trials is not None else DEFAULT_TRIALS
    fr = run_fit(lab, a.test, trials=trials, fidelity=a.fidelity, storage=a.storage, study_name=name, jobs=a.jobs, seed=a.seed)
    st = fr.study
    n_done = count_trials(st)
    print(f"study '{name}' in {a.storage or 'sqlite:///studies/capper.db'}: {n_done} trials"
          + (f" ({fr.trials_run} new)" if fr.trials_run else " (finished earlier; stored result)"))
    print(f"measured settings from test {a.test}: " + ", ".join(f"{k} = {v:.4g}" for k, v in fr.settings.items()))
    print("fitted: " + ", ".join(f"{k} = {v:.4f}" for k, v in fr.fitted.items()) + f" (loss {st.best_value:.4g})")
    ref = fr.reference
    m_avg = case_metrics(ref, simulate(ref.config.replace(**fr.fitted), "averaged"))
    sw = simulate(ref.config.replace(**fr.fitted), "switching")
    m_sw = case_metrics(ref, sw)
    print(f"switching check on test {a.test}: " + ", ".join(f"{k} = {m_sw[k]:+.3f}" for k in LOSS_SCALES)
          + f"  ({sw.summary['wall_time_s'] * 1e3:.0f} ms, {sw.summary['switching_freq_rot_hz'] / 1e3:.1f} kHz)")
    report: dict[str, Any] = {
        "reference_test": a.test,
        "fitted": fr.fitted,
        "nominal": fr.nominal,
        "study": {"storage": a.storage or "sqlite:///studies/capper.db", "name": name, "trials": n_done, "best_loss": st.best_value, "sampler": "QMCSampler(sobol) then CmaEsSampler", "seed": a.seed},
        "measured_settings": fr.settings,
        "switching_check": {"test": a.test, "averaged": m_avg, "switching": m_sw, "wall_time_s": sw.summary["wall_time_s"], "switching_freq_rot_hz": sw.summary["switching_freq_rot_hz"]},
    }
    if not a.no_validate:
        left_out: dict[int, str] = {}
        cases = prepare_cases(lab, model=ref.config.model, progress=True, left_out=left_out)
        for n, why in left_out.items():
            print(f"test {n} left out (cannot be aligned): {why}")
        rows, summary = validation(cases, fr.nominal, fr.fitted)
        _print_table(rows, summary)
        report["reference_check"] = reference_check(cases, a.test)
        print(reference_check_text(report["reference_check"]))
        report["tests"] = rows
        report["summary"] = summary
        if left_out:
            report["left_out"] = {str(n): why for n, why in left_out.items()}
        from capper_tune.twin.config import characteristic_for_lab

        ch = characteristic_for_lab(lab)
        report["characteristic"] = {"degree": ch.degree, "theta_max_deg": math.degrees(ch.theta_max_rad), "alphas": ch.alphas, "alpha_std": ch.alpha_std}
        paths = fit_plots(cases, fr.nominal, fr.fitted, st, rows, a.test, plots_dir, lab.machine.container.thread_pitch_mm)
        for p in paths:
            print(f"wrote plot: {p}")
    else:
        paths = []
    report["wall_time_s"] = fr.wall_s
    write_text(report_path, json.dumps(_clean(report), indent=2))
    print(f"wrote report: {report_path}")
    from capper_tune.summary import fit_doc

    if a.no_validate:  # a worker of a parallel study: the run with the validation writes the note
        from capper_tune.report_html import write_html

        print(f"wrote page: {write_html(report_path.with_suffix('.html'), fit_doc(_clean(report)))}")
    else:
        share(st, fit_doc(_clean(report)), paths, trial=st.best_trial, artifacts=artifacts, report_path=report_path)
    return 0
