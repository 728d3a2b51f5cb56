"""The report of ``capper-tune diagnose --tests SPEC`` and its printed summary.

The report holds issue 13's contract: ``accepted``; ``final_model`` (``base``,
``effects``, ``population``, ``samples``); ``uncertainty``; ``tests[i]`` with ``before``
and ``after`` (the cross-validated predictions of the base and the final model), ``fold``,
``measured`` and ``interval90``; ``cv``. Besides: each test's nominal and in-sample
metrics, ``candidates`` (every round's evidence), ``correlation``, ``free_spin`` (what the
free spin before contact says the base and the final model lack,
:mod:`capper_tune.identify.free_spin`), the prior, the study and the method. The search itself is :mod:`capper_tune.identify.campaign_diagnose`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

from capper_tune.identify import predictive
from capper_tune.identify.campaign import (
    PRIOR_NU,
    FitOutcome,
    _measured,
    dispersion,
    fast_free_spin_error,
    space_for,
    split_params,
)
from capper_tune.identify.campaign_run import (
    _inside,
    _metrics,
    _print_table,
    alpha_mean_interval,
    nominal_and_own,
    samples_of,
    summarise_rows,
)
from capper_tune.identify.cases import Case
from capper_tune.identify.free_spin import free_spin_check
from capper_tune.identify.jackknife import Jackknife

__all__ = ["build_report", "print_summary"]


def _dmetrics(case: Case, r: Any) -> dict[str, float]:
    """The five comparison metrics, the vertical torque residual's RMS and the free-spin
    torque error of one run."""
    from capper_tune.identify.diagnose.scoring import vert_torque_rms

    m = _metrics(case, r)
    m["vert_torque_rms_Nm"] = float("nan") if isinstance(r, Exception) else vert_torque_rms(case, r)
    m["free_spin_torque_error_Nm"] = float("nan") if isinstance(r, Exception) else fast_free_spin_error(_measured(case), r)
    return m


def _changes(params: Mapping[str, float], alpha: float) -> dict[str, Any]:
    base, eff = split_params(params)
    return {**base, "effects": eff, "alpha": float(alpha)}


def build_report(s: Any, spec: str, model: list[str], full: FitOutcome, jk: Jackknife, pred: Mapping[int, Any], per_fold: list[dict[str, Any]],
                 pred_base: Mapping[int, Any], history: list[dict[str, Any]], cv_after: float, cv_before: float, t0: float,
                 left_out: Mapping[int, str], cands: Sequence[str], rounds: int) -> dict[str, Any]:
    """The report of a campaign diagnose (issue 13's contract, see the module docstring)
    of the search ``s`` (:class:`~capper_tune.identify.campaign_diagnose._Search`): the
    final model ``model`` at ``full`` with the jackknife ``jk``, the cross-validated
    predictions ``pred`` (the final model) and ``pred_base`` (the base model), each test's
    nominal and in-sample metrics, the intervals and the method."""
    pf = full.profile
    cs = full.cases
    space = space_for(model)
    kappa = dispersion(pf.loss, len(full.shared), terms=5)
    nom, fitted = nominal_and_own(cs, [_changes(full.shared, a) for a in pf.alpha], s.fidelity, _dmetrics)
    rows = []
    for i, c in enumerate(cs):
        p = pred[c.test]
        _, em = c.measured
        meas = {"final_wrap_angle_deg": em.final_wrap_deg, "closure_time_ms": em.closure_time_ms}
        rows.append({
            "test": c.test, "series": c.series, "fold": s.fold_of[c.test] + 1,
            "engagement_angle_deg": math.degrees(c.alignment.engagement_angle_rad),
            "nominal": nom[i], "before": pred_base[c.test]["after"], "after": p["after"], "fitted": fitted[i],
            "measured": meas, "interval90": p["interval90"],
            "interval90_before": pred_base[c.test]["interval90"],
            "inside90": {k: _inside(meas[k], p["interval90"][k]) for k in meas},
            "alpha": float(pf.alpha[i]),
        })  # fmt: skip
    summary, cover = summarise_rows(rows)
    speeds = [c.config.recipe.head_speed_rpm * (math.pi / 30.0) for c in cs]
    spin = {k: free_spin_check([r[src]["free_spin_torque_error_Nm"] for r in rows], speeds)
            for k, src in (("base", "before"), ("final", "fitted"))}
    unc = jk.intervals(space)
    unc["population.alpha_mean"] = alpha_mean_interval(pf, kappa)
    base, eff = split_params(full.shared)
    return {
        "kind": "diagnose-tests",
        "tests_spec": spec,
        "tests_fitted": [c.test for c in cs],
        "accepted": list(model),
        "final_model": {
            "base": base,
            "effects": eff,
            "population": {"alpha_mean": pf.mean, "alpha_sd": pf.sd},
            "samples": samples_of(cs, pf),
        },
        "uncertainty": unc,
        "correlation": jk.correlation(),
        "candidates": history,
        "tests": rows,
        "summary": summary,
        "interval_coverage": cover,
        "free_spin": spin,
        "cv": {
            "folds": s.folds,
            "assignment": {str(t): f + 1 for t, f in s.fold_of.items()},
            "heldout_loss_before": cv_before,
            "heldout_loss_after": cv_after,
            "heldout_loss_note": "typical fit loss over the tests, geometric mean of (1 + L) minus 1; before: the base model (no effects), "
                                 "after: the final model, each test predicted by the fold that did not see it, at its alpha_mean",
            "per_fold": per_fold,
        },
        "prior": {"alpha_sd_relative_tester": s.prior_cv, "pseudo_tests": PRIOR_NU,
                  "alpha_mean": {"mean": s.mean_prior[0], "sd": s.mean_prior[1]} if s.mean_prior else None},
        "measured_settings": full.settings,
        "study": {"storage": s.storage or "sqlite:///studies/capper.db", "name": s.name, "seed": s.seed,
                  "candidates": list(cands), "rounds": rounds},
        "method": {
            "acceptance": "greedy: Delta BIC over all tests < 0 (quasi-likelihood, the model's dispersion), then a lower typical "
                          "held-out loss over K folds by test and every parameter identifiable",
            "intervals_shared": f"delete-a-fold jackknife over tests ({s.folds} folds), t quantile with {s.folds - 1} dof",
            "interval90": predictive.describe(s.draws),
        },
        "left_out": {str(n): why for n, why in left_out.items()},
        "wall_time_s": time.perf_counter() - t0,
    }


def print_summary(rep: Mapping[str, Any]) -> None:
    """The report's table, candidates, accepted effects, intervals and held-out losses, printed."""
    _print_table(rep)
    print("candidates (Delta BIC over all tests; held-out loss where cross-validated):")
    for r in rep["candidates"]:
        h = "" if r["heldout_loss"] is None else f", held-out {r['heldout_loss']:.4g}"
        print(f"  round {r['round']}: {'+'.join([*r['with'], r['effect']]):28s} Delta BIC {r['delta_bic']:+9.2f}{h}{', not identifiable' if r['identifiable'] is False else ''}"
              f"{'  ACCEPTED' if r['accepted'] else ''}")
    print("accepted: " + (", ".join(rep["accepted"]) or "nothing"))
    for k, u in rep["uncertainty"].items():
        print(f"  {k}: {u['value']:.5g}, 95 % [{u['lo95']:.5g}, {u['hi95']:.5g}]" + ("" if u["identifiable"] else "  not identifiable (reaches its search bound)"))
    if "free_spin" in rep:
        print(f"free spin before contact (the torque the twin lacks, by head speed): final model: {rep['free_spin']['final']['reading']}; "
              f"base model: {rep['free_spin']['base']['reading']}")
    print(f"cv: {rep['cv']['folds']} folds, typical held-out loss before {rep['cv']['heldout_loss_before']:.4g}, after {rep['cv']['heldout_loss_after']:.4g}")
