"""Fitting the twin to a reference test (seed chapter 6.4): ``capper-tune fit``.

1. Every lab test is aligned (:mod:`capper_tune.align`) and given its own recipe and its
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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pandas as pd
from tqdm import tqdm

from capper_tune.align import Alignment, align_lab
from capper_tune.config import Config, ModelSettings, config_for_test
from capper_tune.errors import InputError
from capper_tune.lab import Lab, Trace, load_lab
from capper_tune.metrics import METRICS, Events, compare, measured_comparison, sim_comparison
from capper_tune.paths import check_output, check_study_name
from capper_tune.sim import DivergedError, SimResult, simulate, simulate_batch
from capper_tune.studies import TrialCounter, count_trials, open_study, tag_trial

__all__ = [
    "FIT_PARAMS",
    "Case",
    "DEFAULT_TRIALS",
    "evaluate",
    "fit_command",
    "fit_loss",
    "measured_settings",
    "prepare_cases",
    "reference_check",
    "reference_check_text",
    "run_fit",
    "series_summary",
]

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
#: loss scales: an error of this size counts 1
LOSS_SCALES = {"final_angle_error_deg": 2.0, "closure_time_error_ms": 5.0, "torque_angle_rms_Nm": 0.05}
_RPM = 60.0 / (2.0 * math.pi)
optuna.logging.set_verbosity(optuna.logging.WARNING)


@dataclass(frozen=True, eq=False)
class Case:
    """One lab test made ready for comparison."""

    test: int
    series: str
    alignment: Alignment
    measured: tuple[pd.DataFrame, Events]
    config: Config


def sensor_disturbance(trace: Trace, al: Alignment, max_harmonic: int = 4) -> dict[str, float] | None:
    """The speed sensor's error, measured as the sensor's speed minus the derivative of the
    angle counter, against the head angle since rotation start, on the constant-speed
    stretch before engagement: the dominant harmonic k, amplitude [rpm] and phase [rad] of
    A sin(k theta + phase). The difference of two measurements of one speed, so the speed
    loop's reaction to the disturbance cancels out."""
    f = trace.frame
    t = f["time_s"].to_numpy()
    th = f["rot_angle_rad"].to_numpy()
    w = f["rot_speed_rad_s"].to_numpy()
    m = (t > al.t_rot_start_s + 0.08) & (t < al.t_engage_s - 0.005)
    if m.sum() < 50:
        return None
    x = th[m] - np.interp(al.t_rot_start_s, t, th)
    if x[-1] - x[0] < 2 * math.pi:
        return None
    d = w[m] - np.gradient(th, t)[m]
    cols = [np.ones_like(x)] + [g(k * x) for k in range(1, max_harmonic + 1) for g in (np.sin, np.cos)]
    c, *_ = np.linalg.lstsq(np.column_stack(cols), d, rcond=None)
    amps = [math.hypot(c[2 * k - 1], c[2 * k]) for k in range(1, max_harmonic + 1)]
    k = int(np.argmax(amps)) + 1
    resid = d - np.column_stack(cols) @ c
    if amps[k - 1] < 3.0 * float(np.std(resid)) / math.sqrt(len(d) / 2):  # not significant
        return None
    return {"speed_dist_amp_rpm": amps[k - 1] * _RPM, "speed_dist_per_rev": float(k), "speed_dist_phase_rad": math.atan2(c[2 * k], c[2 * k - 1])}


def speed_pi_gains(trace: Trace, al: Alignment, pole_pairs: float, i_lim: float) -> dict[str, float] | None:
    """The drive's own rotational speed PI, identified from its logged current reference:
    i_q* = K_p e + K_i int(e) dt + c, with e = P (omega_ref - omega_meas) the electrical speed
    error the controller sees, by least squares over the turning phase where the output is
    not at its limit. Returned only when the law explains the log (R^2 > 0.98)."""
    f = trace.frame
    t = f["time_s"].to_numpy()
    e = pole_pairs * (f["ref_rot_speed_rad_s"].to_numpy() - f["rot_speed_rad_s"].to_numpy())
    iq = f["iq_ref_rot_A"].to_numpy()
    ie = np.concatenate([[0.0], np.cumsum(0.5 * (e[1:] + e[:-1]) * np.diff(t))])
    m = (t > al.t_rot_start_s + 0.05) & (t < al.t_stop_s - 0.003) & (np.abs(iq) < 0.95 * i_lim)
    if m.sum() < 50:
        return None
    x = np.column_stack([e[m], ie[m], np.ones(m.sum())])
    c, *_ = np.linalg.lstsq(x, iq[m], rcond=None)
    r2 = 1.0 - float(np.var(iq[m] - x @ c)) / max(float(np.var(iq[m])), 1e-12)
    if r2 < 0.98 or c[0] <= 0 or c[1] < 0:
        return None
    return {"rot_kp": float(c[0]), "rot_ki": float(c[1])}


def drive_release(trace: Trace, al: Alignment) -> float | None:
    """How long after the head stops the drive ends the closure [s]: the reference leaves
    the closure speed towards zero (the drive switches the spindle off)."""
    f = trace.frame
    t, ref = f["time_s"].to_numpy(), f["ref_rot_speed_rad_s"].to_numpy()
    lvl = al.closure_speed_rad_s if math.isfinite(al.closure_speed_rad_s) else None
    if not lvl:
        return None
    after = (t > al.t_stop_s) & (ref < 0.98 * lvl)
    if not after.any():
        return None
    i = int(np.argmax(after))
    return float(t[max(i - 1, 0)] - al.t_stop_s) if t[i] - al.t_stop_s > 0 else None


def measured_settings(trace: Trace, al: Alignment, machine: Any = None, i_lim: float | None = None) -> dict[str, float]:
    """Model settings the trace records directly: the reference rate limit [rpm/s] (fitted
    on the rotation-start ramp), the speed-sensor disturbance (:func:`sensor_disturbance`)
    and the drive's speed PI gains (:func:`speed_pi_gains`)."""
    f = trace.frame
    t, ref = f["time_s"].to_numpy(), f["ref_rot_speed_rad_s"].to_numpy()
    top = al.head_speed_rad_s if math.isfinite(al.head_speed_rad_s) else np.nanmax(ref)
    i0 = int(np.searchsorted(t, al.t_rot_start_s))
    seg = slice(max(i0 - 2, 0), i0 + 200)
    ts, rs = t[seg], ref[seg]
    m = (rs > 0.05 * top) & (rs < 0.95 * top)
    out: dict[str, float] = {}
    if m.sum() >= 3:
        slope = float(np.polyfit(ts[m], rs[m], 1)[0])
        if slope > 0:
            out["rot_ref_ramp_rpm_per_s"] = slope * _RPM
    d = sensor_disturbance(trace, al)
    if d:
        out.update(d)
    rel = drive_release(trace, al)
    if rel is not None:
        out["stall_release_s"] = rel
    if machine is not None and i_lim is not None:
        g = speed_pi_gains(trace, al, machine.rotational.motor.pole_pairs, i_lim)
        if g:
            out.update(g)
    return out


def _alignment(lab: Lab, test: int) -> Alignment:
    """The alignment of ``test`` within its campaign (:func:`capper_tune.align.align_lab`);
    raises the InputError of a trace that cannot be aligned."""
    lab.plan.row(test)  # InputError naming tests.csv when absent from the plan
    al = align_lab(lab)[test]
    if isinstance(al, InputError):
        raise al
    return al


def prepare_cases(lab: Lab, tests: Iterable[int] | None = None, model: ModelSettings | None = None, progress: bool = False) -> list[Case]:
    """Align each test and build its config with its own detected engagement angle."""
    out = []
    tests = list(tests if tests is not None else lab.plan.tests)
    for n in tqdm(tests, desc="aligning tests", unit="test", disable=not progress, leave=False):
        row = lab.plan.row(n)
        tr = lab.trace(n)
        al = _alignment(lab, n)
        cfg = config_for_test(lab, n, model=model).replace(engagement_angle_deg=math.degrees(al.engagement_angle_rad))
        out.append(Case(n, row.series, al, measured_comparison(tr, al), cfg))
    return out


def case_metrics(case: Case, res: SimResult) -> dict[str, float]:
    return compare(sim_comparison(res), case.measured)


def fit_loss(m: Mapping[str, float]) -> float:
    """Sum of squared normalised errors; a missing event (NaN) costs 1e4."""
    total = 0.0
    for k, s in LOSS_SCALES.items():
        v = m[k]
        total += 1e4 if not math.isfinite(v) else (v / s) ** 2
    return total


def evaluate(cases: Sequence[Case], changes: Mapping[str, Any], fidelity: str = "averaged", threads: int | None = None) -> list[dict[str, float]]:
    """Metrics of every case with ``changes`` applied (one batch in the core)."""
    cfgs = [c.config.replace(**changes) for c in cases]
    res = simulate_batch(cfgs, fidelity, threads=threads, return_exceptions=True)
    out = []
    for c, r in zip(cases, res, strict=True):
        if isinstance(r, Exception):
            out.append(dict.fromkeys(METRICS, float("nan")))
        else:
            out.append(case_metrics(c, r))
    return out


def series_summary(rows: Sequence[Mapping[str, Any]], key: str) -> dict[str, dict[str, float]]:
    """Mean absolute value of each metric per series (and 'all')."""
    out: dict[str, dict[str, float]] = {}
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(r["series"], []).append(r)
    groups["all"] = list(rows)
    for s, rs in groups.items():
        out[s] = {m: float(np.nanmean([abs(r[key][m]) for r in rs])) for m in METRICS}
    return out


#: a reference sample farther than this many standard deviations from the other tests of
#: its series, in seat angle or run-down torque, is reported as atypical
TYPICAL_SD = 1.5


def _sample_signature(case: Case) -> tuple[float, float]:
    """What a test's sample itself shows, from the measurement alone: the angle its cap
    turns from thread engagement to seat [deg], and its run-down torque [Nm], the median
    measured torque over the middle half of the wrap angle between engagement and the
    slowing (the level that the torque-load rate alpha scales)."""
    al = case.alignment
    cm, em = case.measured
    seat = math.degrees(al.final_wrap_angle_rad - al.engagement_angle_rad)
    w = cm["wrap_deg"].to_numpy()
    e = math.degrees(al.engagement_angle_rad)
    w_slow = float(np.interp(em.t_slowing_s, cm["t_s"].to_numpy(), w)) if math.isfinite(em.t_slowing_s) else float("nan")
    m = (w >= e + 0.25 * (w_slow - e)) & (w <= e + 0.75 * (w_slow - e))
    level = float(np.median(cm["torque_Nm"].to_numpy()[m])) if m.any() else float("nan")
    return seat, level


def _mean_sd(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    return {"mean": float(np.mean(x)) if len(x) else float("nan"), "sd": float(np.std(x, ddof=1)) if len(x) > 1 else 0.0}


def reference_check(cases: Sequence[Case], ref_test: int) -> dict[str, Any]:
    """How typical the reference test's sample is of its series, from the measurements alone.

    A twin that reproduces its reference test carries that sample's own difference from the
    others into every prediction: caps and bottles differ from sample to sample in where
    the cap seats (thread and finish tolerances) and in their torque level. Each test's
    seat angle (engagement to seat) [deg] and run-down torque [Nm] (:func:`_sample_signature`)
    is compared with the *other* tests of its series: z = (x - mean) / sd over them, so an
    outlier does not widen its own yardstick. The reference is flagged when either |z|
    exceeds :data:`TYPICAL_SD` (with at least three tests in its series); the most typical
    test of each series (smallest z_seat^2 + z_torque^2) is named, as the reference a
    second fit could use.
    """
    sig = {c.test: (c.series, *_sample_signature(c)) for c in cases}
    if ref_test not in sig:
        raise KeyError(ref_test)
    stats: dict[str, dict[str, Any]] = {}
    z: dict[int, tuple[float, float]] = {}
    others: dict[int, list[dict[str, float]]] = {}  # mean and sd of the other tests
    for s in dict.fromkeys(v[0] for v in sig.values()):
        tests = [t for t, v in sig.items() if v[0] == s]
        cols = np.array([[sig[t][1], sig[t][2]] for t in tests])
        for i, t in enumerate(tests):
            rest = np.delete(cols, i, axis=0)
            others[t] = ms = [_mean_sd(rest[:, j]) for j in range(2)]
            if len(rest) < 2:
                z[t] = (0.0, 0.0)
                continue
            z[t] = tuple(float((x - m["mean"]) / m["sd"]) if m["sd"] > 0 and math.isfinite(x) else 0.0 for x, m in zip(cols[i], ms, strict=True))
        typical = min(tests, key=lambda t: z[t][0] ** 2 + z[t][1] ** 2)
        stats[s] = {"tests": len(tests),
                    "seat_angle_deg": _mean_sd(cols[:, 0]), "rundown_torque_Nm": _mean_sd(cols[:, 1]),
                    "most_typical_test": typical}
    series, seat, level = sig[ref_test]
    zs, zl = z[ref_test]
    return {
        "test": ref_test,
        "series": series,
        "seat_angle_deg": seat,
        "seat_angle_z": zs,
        "rundown_torque_Nm": level,
        "rundown_torque_z": zl,
        "others": {"tests": stats[series]["tests"] - 1, "seat_angle_deg": others[ref_test][0], "rundown_torque_Nm": others[ref_test][1]},
        "atypical": bool(max(abs(zs), abs(zl)) > TYPICAL_SD and stats[series]["tests"] >= 3),
        "series_stats": stats,
    }


def reference_check_text(chk: Mapping[str, Any]) -> str:
    """Two lines for the terminal: the reference sample against its series, and the verdict."""
    sa, rt = chk["others"]["seat_angle_deg"], chk["others"]["rundown_torque_Nm"]
    line = (f"reference check: test {chk['test']} seats {chk['seat_angle_deg']:.1f} deg after engagement "
            f"({chk['seat_angle_z']:+.1f} sd from the other {chk['series']} tests, {sa['mean']:.1f} +- {sa['sd']:.1f} deg), "
            f"run-down torque {chk['rundown_torque_Nm']:.3f} Nm ({chk['rundown_torque_z']:+.1f} sd; {rt['mean']:.3f} +- {rt['sd']:.3f} Nm)")
    typical = ", ".join(f"{s} test {v['most_typical_test']}" for s, v in chk["series_stats"].items())
    if chk["atypical"]:
        return line + f"\n  an atypical sample: its difference carries into every prediction; most typical: {typical}"
    return line + f"\n  a typical sample (most typical: {typical})"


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
    storage: str | None = None,
    study_name: str | None = None,
    jobs: int = 1,
    seed: int = 0,
    progress: bool = True,
    model: ModelSettings | None = None,
) -> FitResult:
    """Run (or resume) the fit study on one reference test."""
    t0 = time.perf_counter()
    name = check_study_name(study_name or f"fit-test-{test}")
    if trials < 1:
        raise InputError("must be >= 1", key="--trials")
    row = lab.plan.row(test)
    tr = lab.trace(test)
    al = _alignment(lab, test)
    settings = measured_settings(tr, al, lab.machine, row.current_limit_rot_A)
    model = dataclasses.replace(model or ModelSettings(), **settings)
    ref = prepare_cases(lab, [test], model=model)[0]
    nominal = {"slowing_torque_Nm": ref.config.recipe.slowing_torque_Nm, "alpha": ref.config.cap.alpha, "engagement_offset_deg": 0.0}
    x0 = {k: float(np.clip(nominal[k], *FIT_PARAMS[k])) for k in FIT_PARAMS}
    study = open_study(storage, name, _explorer(seed))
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

    def objective(trial: optuna.Trial) -> float:
        tag_trial(trial)
        ch = {k: trial.suggest_float(k, lo, hi) for k, (lo, hi) in FIT_PARAMS.items()}
        res = simulate(ref.config.replace(**ch), fidelity)
        m = case_metrics(ref, res)
        for k, v in m.items():
            trial.set_user_attr(k, v if math.isfinite(v) else None)
        return fit_loss(m)

    done = count_trials(study)
    remaining = trials - done
    if remaining > 0:
        # The loss has several basins (alpha, the slowing torque and the engagement offset
        # trade against each other on one test), so a quasi-random global stage comes first,
        # then CMA-ES refines from the best point; the stage follows from the trial count,
        # so a resumed study continues where it stopped.
        bar = tqdm(total=trials, initial=done, desc=f"fit {name}", unit="trial", disable=not progress)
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
        cases = prepare_cases(lab, model=ref.config.model, progress=True)
        rows, summary = validation(cases, fr.nominal, fr.fitted)
        _print_table(rows, summary)
        report["reference_check"] = reference_check(cases, a.test)
        print(reference_check_text(report["reference_check"]))
        report["tests"] = rows
        report["summary"] = summary
        from capper_tune.config import characteristic_for_lab

        ch = characteristic_for_lab(lab)
        report["characteristic"] = {"degree": ch.degree, "theta_max_deg": math.degrees(ch.theta_max_rad), "alphas": ch.alphas, "alpha_std": ch.alpha_std}
        paths = fit_plots(cases, fr.nominal, fr.fitted, st, rows, a.test, plots_dir, lab.machine.container.thread_pitch_mm)
        for p in paths:
            print(f"wrote plot: {p}")
    report["wall_time_s"] = fr.wall_s
    report_path.write_text(json.dumps(_clean(report), indent=2))
    print(f"wrote report: {report_path}")
    return 0
