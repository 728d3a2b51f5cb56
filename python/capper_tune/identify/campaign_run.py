"""``capper-tune fit --tests SPEC``: the campaign fit of :mod:`capper_tune.identify.campaign`
on all the tests, K folds fitted without their tests, each held-out test predicted from
its fold's population with a 90 % interval, the report and the printed table.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from capper_tune.errors import InputError
from capper_tune.identify.campaign import (
    ALPHA_BOUNDS,
    DEFAULT_CAMPAIGN_TRIALS,
    DEFAULT_FOLDS,
    INTERVAL_PROBS,
    PRIOR_NU,
    FitOutcome,
    Profile,
    _with_settings,
    assign_folds,
    dispersion,
    fit_campaign,
    profile_intervals,
)
from capper_tune.identify.campaign_plots import campaign_plots
from capper_tune.identify.cases import (
    LOSS_SCALES,
    Case,
    case_metrics,
    fit_loss,
    prepare_cases,
    series_summary,
)
from capper_tune.identify.metrics import METRICS
from capper_tune.identify.testspec import parse_tests, spec_label
from capper_tune.io.campaign import Lab, load_lab
from capper_tune.paths import check_output, check_study_name, default_storage, write_text
from capper_tune.publish import artifact_dir
from capper_tune.twin.sim import SimResult, simulate_batch

__all__ = ["campaign_command", "predict_heldout", "run_campaign"]

_LOSS_KEYS = tuple(LOSS_SCALES)


# --------------------------------------------------------------------------------------
# predictions and the command
# --------------------------------------------------------------------------------------


def _full_runs(cases: Sequence[Case], changes: Sequence[Mapping[str, Any]], fidelity: str) -> list[SimResult | Exception]:
    cfgs = [c.config.replace(**ch) for c, ch in zip(cases, changes, strict=True)]
    return simulate_batch(cfgs, fidelity, return_exceptions=True)


def _metrics(case: Case, r: SimResult | Exception) -> dict[str, float]:
    return dict.fromkeys(METRICS, float("nan")) if isinstance(r, Exception) else case_metrics(case, r)


def predict_heldout(cases: Sequence[Case], shared: Mapping[str, float], mean: float, sd: float, fidelity: str) -> list[dict[str, Any]]:
    """Per held-out case: metrics at alpha = mean, and the 90 % intervals of the final wrap
    angle and closure time over the population's quantiles :data:`INTERVAL_PROBS`."""
    from scipy.stats import norm

    qs = [float(np.clip(mean + sd * norm.ppf(p), *ALPHA_BOUNDS)) for p in INTERVAL_PROBS]
    changes = []
    for _c in cases:
        changes.append({**shared, "alpha": float(mean)})
        changes += [{**shared, "alpha": q} for q in qs]
    rep = [c for c in cases for _ in range(1 + len(qs))]
    res = _full_runs(rep, changes, fidelity)
    out = []
    w = 1 + len(qs)
    for j, c in enumerate(cases):
        chunk = res[j * w : (j + 1) * w]
        after = _metrics(c, chunk[0])
        fa = [r.summary["final_wrap_angle_deg"] for r in chunk[1:] if not isinstance(r, Exception)]
        ct = [r.summary["closure_time_ms"] for r in chunk[1:] if not isinstance(r, Exception)]
        iv = {
            "final_wrap_angle_deg": [float(np.nanmin(fa)), float(np.nanmax(fa))] if fa else [None, None],
            "closure_time_ms": [float(np.nanmin(ct)), float(np.nanmax(ct))] if ct and np.isfinite(ct).any() else [None, None],
        }
        out.append({"after": after, "interval90": iv, "alpha_quantiles": qs})
    return out


def nominal_and_own(cs: Sequence[Case], own: Sequence[Mapping[str, Any]], fidelity: str,
                    metrics: Any) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """``metrics`` of each test at the nominal machine (the recipe's slowing torque, alpha 1,
    no engagement offset) and at its own ``own`` changes (the fit, each sample's alpha),
    from one batch of full runs."""
    nominal = [{"slowing_torque_Nm": c.config.recipe.slowing_torque_Nm, "alpha": 1.0, "engagement_offset_deg": 0.0} for c in cs]
    res = _full_runs([*cs, *cs], [*nominal, *own], fidelity)
    return ([metrics(c, r) for c, r in zip(cs, res[: len(cs)], strict=True)],
            [metrics(c, r) for c, r in zip(cs, res[len(cs):], strict=True)])


def _inside(v: float, iv: Sequence[float | None]) -> bool | None:
    if iv[0] is None or iv[1] is None or not math.isfinite(v):
        return None
    return bool(iv[0] <= v <= iv[1])


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def summarise_rows(rows: Sequence[Mapping[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per series, the mean |error| before, after (cross-validated) and fitted; and each
    90 % interval's coverage and mean width over the tests."""
    sb, sa, sf = series_summary(rows, "before"), series_summary(rows, "after"), series_summary(rows, "fitted")
    summary = {s: {"before": sb[s], "after": sa[s], "fitted": sf[s]} for s in sb}
    cover: dict[str, Any] = {}
    for key in ("final_wrap_angle_deg", "closure_time_ms"):
        ins = [r["inside90"][key] for r in rows if r["inside90"][key] is not None]
        widths = [r["interval90"][key][1] - r["interval90"][key][0] for r in rows if r["interval90"][key][0] is not None]
        cover[key] = {"coverage": float(np.mean(ins)) if ins else None, "n": len(ins), "mean_width": float(np.mean(widths)) if widths else None}
    return summary, cover


def alpha_mean_interval(pf: Profile, kappa: float) -> dict[str, Any]:
    """The population mean's 95 % interval (normal, the samples' spread and posterior
    variances over n, times the dispersion)."""
    se_mean = float(math.sqrt(kappa * (pf.sd**2 + float(np.mean(pf.alpha_var))) / len(pf.alpha)))
    return {"value": pf.mean, "lo95": pf.mean - 1.96 * se_mean, "hi95": pf.mean + 1.96 * se_mean, "identifiable": True,
            "method": "normal: sqrt((alpha_sd^2 + mean posterior variance) / n)"}


def samples_of(cs: Sequence[Case], pf: Profile) -> dict[str, dict[str, Any]]:
    """Each sample's alpha, its posterior sd, and whether it sits at a bound."""
    return {str(c.test): {"alpha": float(a), "alpha_sd_posterior": float(math.sqrt(v)),
                          "at_bound": bool(a <= ALPHA_BOUNDS[0] * 1.001 or a >= ALPHA_BOUNDS[1] * 0.999)}
            for c, a, v in zip(cs, pf.alpha, pf.alpha_var, strict=True)}


def campaign_cases(lab: Lab, tests: Sequence[int], *, progress: bool, log: Any, need: int, what: str
                   ) -> tuple[list[Case], dict[int, str], float]:
    """The aligned cases of ``tests`` (a test that cannot be aligned is left out with its
    reason, logged; fewer than ``need`` left is an InputError on ``--tests``), the reasons,
    and the tester curves' relative spread of alpha (the weak prior on the population's sd)."""
    from capper_tune.twin.config import characteristic_for_lab

    left_out: dict[int, str] = {}
    cases = prepare_cases(lab, tests, progress=progress, left_out=left_out)
    for n, why in left_out.items():
        log(f"test {n} left out (cannot be aligned): {why}")
    if len(cases) < need:
        raise InputError(f"{len(cases)} alignable tests; {what} needs at least {need}", key="--tests")
    ch = characteristic_for_lab(lab)
    alphas = np.array(list(ch.alphas.values()), dtype=np.float64)
    prior_cv = float(ch.alpha_std / np.mean(alphas)) if len(alphas) > 1 else 0.03
    return cases, left_out, prior_cv


def check_folds(folds: int | None, tests: Sequence[int]) -> None:
    """An explicit ``--folds`` must lie between 2 and the number of tests of ``--tests``."""
    if folds is not None and (folds < 2 or folds > len(tests)):
        raise InputError(f"must be between 2 and the number of tests ({len(tests)}), got {folds}", key="--folds")


def resolve_folds(folds: int | None, n_cases: int, log: Any) -> int:
    """The folds of a campaign: ``folds`` where given (``--folds``), else ``DEFAULT_FOLDS``,
    or one fold per test where fewer tests than that could be aligned (logged)."""
    if folds is not None:
        return folds
    k = min(DEFAULT_FOLDS, n_cases)
    if k < DEFAULT_FOLDS:
        log(f"{n_cases} tests: {k} folds, one test each (the default is {DEFAULT_FOLDS})")
    return k


def tester_mean_prior(lab: Lab, prior_cv: float) -> tuple[float, float]:
    """The tester curves' prior on the population's alpha_mean: N(1, (cv / sqrt(n))^2).

    The characteristic f is fitted to the n tester curves with their alphas normalised to
    mean 1 (:mod:`capper_tune.twin.characteristic`), and the tester's samples are of the
    campaign's lot: the lot's mean alpha is 1 within the standard error of a mean of n
    samples of relative spread cv. Without it the mean takes up any torque the model lacks
    (an extra friction moves alpha_mean, not the effect) and trades against the
    engagement offset along a ridge of the loss."""
    from capper_tune.twin.config import characteristic_for_lab

    n = max(len(characteristic_for_lab(lab).alphas), 1)
    return 1.0, max(prior_cv, 1e-3) / math.sqrt(n)


def run_campaign(lab: Lab, spec: str, *, trials: int = DEFAULT_CAMPAIGN_TRIALS, folds: int | None = None, storage: str | None = None,
                 study: str | None = None, seed: int = 0, fidelity: str = "averaged", progress: bool = True, log: Any = print) -> dict[str, Any]:
    """The whole campaign fit: full fit, K-fold predictions, intervals; returns the report.
    ``folds``: K (None: :func:`resolve_folds`)."""
    t0 = time.perf_counter()
    tests = parse_tests(spec, lab.plan.tests)
    if trials < 2:
        raise InputError("must be >= 2", key="--trials")
    name = check_study_name(study or f"fit-tests-{spec_label(spec)}")
    check_folds(folds, tests)
    cases, left_out, prior_cv = campaign_cases(lab, tests, progress=progress, log=log, need=3, what="the campaign fit")
    folds = resolve_folds(folds, len(cases), log)
    fold_of = assign_folds(cases, folds)
    log(f"campaign fit of {len(cases)} tests ({', '.join(sorted({c.series for c in cases}))}), {folds} folds, {trials} trials per fit; "
        f"tester alpha spread {100 * prior_cv:.1f} % as the prior on alpha_sd")

    # the full fit
    full = fit_campaign(lab, cases, trials=trials, prior_cv=prior_cv, storage=storage, study_name=name, seed=seed, fidelity=fidelity,
                        progress=progress, desc="fit all tests")
    pf = full.profile
    log("fitted (all tests): " + ", ".join(f"{k} = {v:.4f}" for k, v in full.shared.items())
        + f", alpha_mean = {pf.mean:.4f}, alpha_sd = {pf.sd:.4f} (value {pf.value:.4g})")

    # cross-validation
    fold_fit: dict[int, FitOutcome] = {}
    pred: dict[int, dict[str, Any]] = {}
    for k in range(folds):
        train = [c for c in cases if fold_of[c.test] != k]
        held = [c for c in cases if fold_of[c.test] == k]
        fo = fit_campaign(lab, train, trials=trials, prior_cv=prior_cv, storage=storage, study_name=f"{name}-fold{k + 1}of{folds}", seed=seed,
                          fidelity=fidelity, progress=progress, desc=f"fold {k + 1}/{folds}")
        fold_fit[k] = fo
        held_s = _with_settings(held, fo.settings)
        for c, p in zip(held, predict_heldout(held_s, fo.shared, fo.profile.mean, fo.profile.sd, fidelity), strict=True):
            pred[c.test] = p
        log(f"fold {k + 1}/{folds}: held out {[c.test for c in held]}; " + ", ".join(f"{kk} = {v:.4f}" for kk, v in fo.shared.items())
            + f", alpha_mean = {fo.profile.mean:.4f}, alpha_sd = {fo.profile.sd:.4f}")

    # before (nominal) and in-sample (own alpha) on all tests, with the full fit's settings
    cs = full.cases
    before, fitted = nominal_and_own(cs, [{**full.shared, "alpha": float(a)} for a in pf.alpha], fidelity, _metrics)

    rows = []
    for i, c in enumerate(cs):
        p = pred[c.test]
        _, em = c.measured
        meas = {"final_wrap_angle_deg": em.final_wrap_deg, "closure_time_ms": em.closure_time_ms}
        rows.append({
            "test": c.test, "series": c.series, "fold": fold_of[c.test] + 1,
            "engagement_angle_deg": math.degrees(c.alignment.engagement_angle_rad),
            "before": before[i], "after": p["after"], "fitted": fitted[i],
            "measured": meas, "interval90": p["interval90"],
            "inside90": {k: _inside(meas[k], p["interval90"][k]) for k in meas},
            "alpha": float(pf.alpha[i]),
        })  # fmt: skip
    summary, cover = summarise_rows(rows)

    def typical(ms: Sequence[Mapping[str, float]]) -> float:
        return float(np.expm1(np.mean([np.log1p(min(fit_loss(m), 1e8)) for m in ms])))

    kappa = dispersion(pf.loss)
    unc = profile_intervals(full.trials, full.shared, kappa)
    unc["population.alpha_mean"] = alpha_mean_interval(pf, kappa)
    report: dict[str, Any] = {
        "tests_spec": spec,
        "tests_fitted": [c.test for c in cs],
        "accepted": [],
        "final_model": {
            "base": dict(full.shared),
            "effects": {},
            "population": {"alpha_mean": pf.mean, "alpha_sd": pf.sd},
            "samples": samples_of(cs, pf),
        },
        "uncertainty": unc,
        "tests": rows,
        "summary": summary,
        "interval_coverage": cover,
        "cv": {
            "folds": folds,
            "assignment": {str(t): f + 1 for t, f in fold_of.items()},
            "heldout_loss_before": typical(before),
            "heldout_loss_after": typical([pred[c.test]["after"] for c in cs]),
            "heldout_loss_note": "typical fit loss over the tests, geometric mean of (1 + L) minus 1; after: each test predicted by the fold that did not see it, at alpha_mean",
            "per_fold": [{"fold": k + 1, "held_out": [c.test for c in cases if fold_of[c.test] == k], **fo.shared,
                          "alpha_mean": fo.profile.mean, "alpha_sd": fo.profile.sd, "settings": dict(fo.settings)}
                         for k, fo in fold_fit.items()],
        },
        "prior": {"alpha_sd_relative_tester": prior_cv, "pseudo_tests": PRIOR_NU},
        "measured_settings": full.settings,
        "study": {"storage": storage or "sqlite:///studies/capper.db", "name": name, "trials_per_fit": trials, "seed": seed,
                  "sampler": "QMCSampler(sobol), then Nelder-Mead from the best trial; alpha_i profiled per trial"},
        "method": {"intervals_shared": f"profile likelihood over the study's trials (chi-square 1 dof, 3.84, times the dispersion {kappa:.3g})",
                   "interval90": "range over the population's quantiles " + ", ".join(f"{p:g}" for p in INTERVAL_PROBS) + " (parameter uncertainty not drawn)"},
        "wall_time_s": time.perf_counter() - t0,
    }
    if left_out:
        report["left_out"] = {str(n): why for n, why in left_out.items()}
    return report


def _print_table(rep: Mapping[str, Any]) -> None:
    print(" test series fold  alpha   angle[deg] before  after(cv)  meas   interval90        closure[ms] before after(cv)  meas    interval90     tq-ang after")
    for r in rep["tests"]:
        fa, ct = r["interval90"]["final_wrap_angle_deg"], r["interval90"]["closure_time_ms"]

        def iv(x: Sequence[Any]) -> str:
            return f"[{x[0]:7.1f},{x[1]:7.1f}]" if x[0] is not None else "[   n/a  ]"

        print(f" {r['test']:4d} {r['series']:>6s} {r['fold']:4d} {r['alpha']:6.3f}   {r['before']['final_angle_error_deg']:+9.2f} {r['after']['final_angle_error_deg']:+9.2f} "
              f"{r['measured']['final_wrap_angle_deg']:7.1f} {iv(fa)}{'*' if r['inside90']['final_wrap_angle_deg'] else ' '}  "
              f"{r['before']['closure_time_error_ms']:+9.2f} {r['after']['closure_time_error_ms']:+9.2f} {r['measured']['closure_time_ms']:7.1f} {iv(ct)}"
              f"{'*' if r['inside90']['closure_time_ms'] else ' '} {r['after']['torque_angle_rms_Nm']:8.3f}")
    print(" (* measured value inside the 90 % interval)")
    print(" mean |.|            angle before / after(cv) / fitted      closure before / after(cv) / fitted      tq-ang before / after(cv) / fitted")
    for s, v in rep["summary"].items():
        print(f"   {s:>5s}        " + "      ".join(" / ".join(f"{v[w][m]:.3f}" for w in ("before", "after", "fitted")) for m in _LOSS_KEYS))
    for k, c in rep["interval_coverage"].items():
        if c["coverage"] is not None:
            print(f" 90 % interval of {k}: coverage {100 * c['coverage']:.0f} % of {c['n']} tests, mean width {c['mean_width']:.2f}")


def campaign_command(a: argparse.Namespace) -> int:
    """``capper-tune fit --tests SPEC``."""
    lab = load_lab(a.data)
    label = spec_label(a.tests)
    name = check_study_name(a.study or f"fit-tests-{label}")
    report_path = check_output(a.report or f"out/fit-tests-{label}/report.json", [lab.root], "--report")
    plots_dir = Path(a.plots or report_path.parent / "plots")
    check_output(plots_dir / "x.png", [lab.root], "--plots")
    artifacts = artifact_dir(a.storage, getattr(a, "artifacts", None))
    check_output(artifacts / "x", [lab.root], "--artifacts")
    trials = a.trials if a.trials is not None else DEFAULT_CAMPAIGN_TRIALS
    rep = run_campaign(lab, a.tests, trials=trials, folds=a.folds, storage=a.storage, study=name, seed=a.seed, fidelity=a.fidelity)
    folds = rep["cv"]["folds"]
    _print_table(rep)
    fm = rep["final_model"]
    print("final model: " + ", ".join(f"{k} = {v:.4f}" for k, v in fm["base"].items())
          + f", alpha_mean = {fm['population']['alpha_mean']:.4f}, alpha_sd = {fm['population']['alpha_sd']:.4f}")
    for k, u in rep["uncertainty"].items():
        print(f"  {k}: {u['value']:.4f}, 95 % [{u['lo95']:.4f}, {u['hi95']:.4f}]" + ("" if u["identifiable"] else "  not identifiable (reaches its search bound)"))
    print(f"cv: {rep['cv']['folds']} folds, typical held-out loss before {rep['cv']['heldout_loss_before']:.4g}, after {rep['cv']['heldout_loss_after']:.4g}")
    print(f"studies '{name}' and '{name}-fold*of{folds}' in {a.storage or 'sqlite:///studies/capper.db'}")
    report_path.parent.mkdir(parents=True, exist_ok=True)
    plots = campaign_plots(rep, plots_dir, lab, a.fidelity)
    for p in plots:
        print(f"wrote plot: {p}")
    write_text(report_path, json.dumps(_clean(rep), indent=2))
    print(f"wrote report: {report_path} ({rep['wall_time_s']:.0f} s)")
    from capper_tune.publish import share
    from capper_tune.studies import make_storage
    from capper_tune.summary import campaign_doc

    study = optuna.load_study(study_name=name, storage=make_storage(a.storage or default_storage()))
    share(study, campaign_doc(_clean(rep)), plots, trial=study.best_trial, artifacts=artifacts, report_path=report_path)
    return 0
