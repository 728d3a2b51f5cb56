""":func:`run_diagnose` (the rounds of candidates, acceptance, before and after), its
plots, and ``capper-tune diagnose``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capper_tune.errors import InputError
from capper_tune.identify.cases import Case, prepare_cases, series_summary
from capper_tune.identify.diagnose.residuals import (
    data_driven_coeffs,
    initial_guess,
    residual_analysis,
)
from capper_tune.identify.diagnose.scoring import (
    ACCEPT_DBIC,
    ACCEPT_EVIDENCE,
    DEFAULT_TRIALS,
    CandidateResult,
    Model,
    _bic_of,
    _losses,
    _run,
    evidence_of,
    heldout_loss,
)
from capper_tune.identify.diagnose.search import fit_candidate
from capper_tune.identify.fit import _clean, _print_table, run_fit
from capper_tune.identify.metrics import METRICS, sim_comparison
from capper_tune.identify.reference_check import reference_check, reference_check_text
from capper_tune.io.campaign import Lab, load_lab
from capper_tune.paths import check_output, check_study_name, write_text
from capper_tune.publish import artifact_dir
from capper_tune.twin.effects import EFFECTS, missing_requires
from capper_tune.twin.sim import simulate

__all__ = ["SINGLE_TEST_CANDIDATES", "diagnose_command", "run_diagnose"]

#: The single-test diagnose's default candidates: the library before the engaged-only
#: forms (engaged_viscous_friction, engaged_friction, engagement_periodic_torque), which
#: one test cannot tell from their always-on or contact-locked relatives; they are in the
#: vocabulary and can be named with ``candidates``. An effect whose ``requires`` are not
#: in the model yet is tried with them, fitted together and accepted together
#: (``top_load_friction`` with ``axial_load``: the friction is what shows on the spindle,
#: and the axial load alone cannot win a round on a campaign that has both; measured on
#: the planted top load, seed 3: evidence -1.46 for axial_load alone, 0.95 for the pair).
#: The pair must also clear the bars against its brought effects alone (the friction adds
#: evidence), see :func:`_adds_to_brought`.
SINGLE_TEST_CANDIDATES = tuple(n for n in EFFECTS if n not in (
    "engaged_viscous_friction", "engaged_friction", "engagement_periodic_torque", "compression_friction",
    "thread_speed_weakening"))



# --------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------


def run_diagnose(
    lab: Lab,
    test: int = 6,
    *,
    max_effects: int = 2,
    trials: int = DEFAULT_TRIALS,
    seed: int = 0,
    storage: str | None = None,
    fit_trials: int | None = None,
    candidates: Sequence[str] | None = None,
    progress: bool = True,
    log: Any = print,
) -> dict[str, Any]:
    """The whole loop; returns the report (see module docstring)."""
    t0 = time.perf_counter()
    fr = run_fit(lab, test, storage=storage, seed=seed, progress=progress, **({"trials": fit_trials} if fit_trials else {}))
    ref_model = fr.reference.config.model
    left_out: dict[int, str] = {}
    cases = prepare_cases(lab, model=ref_model, progress=progress, left_out=left_out)
    for n, why in left_out.items():
        log(f"test {n} left out (cannot be aligned): {why}")
    ref = next(c for c in cases if c.test == test)
    held = [c for c in cases if c.test != test]
    ref_check = reference_check(cases, test)
    log(reference_check_text(ref_check))
    current = Model(dict(fr.fitted))
    base_model = Model(dict(fr.fitted))
    log(f"base fit (study fit-test-{test}): slowing_torque_Nm = {fr.fitted['slowing_torque_Nm']:.4f}, alpha = {fr.fitted['alpha']:.4f}")
    held_m, _ = _losses(held, current)
    cur_held = heldout_loss(held_m)
    cur_bic = _bic_of(cases, current)
    _, base_results = _losses(cases, current)
    analysis_before = residual_analysis(cases, base_results, lab)
    names = list(candidates or SINGLE_TEST_CANDIDATES)
    accepted: list[str] = []
    all_cands: list[dict[str, Any]] = []
    rounds = []
    made: list[Any] = []  # the candidate studies, in order, for their notes
    for rnd in range(1, max_effects + 1):
        pool = [n for n in names if n not in accepted and set(missing_requires(n, current.effects)) <= set(names)]
        if not pool:
            break
        # The round's baseline: the current model refitted with the same budget, so that a
        # candidate's evidence is what its effect adds, not a luckier optimiser run.
        null, _ = fit_candidate(ref, current, None, trials=trials, seed=seed, storage=storage, study_name=check_study_name(f"diagnose-test-{test}-r{rnd}-current"), progress=progress, studies=made)
        hm, _ = _losses(held, null)
        null_held = heldout_loss(hm)
        if null_held < cur_held:
            current, cur_held = null, null_held
            cur_bic = _bic_of(cases, current)
        log(f"round {rnd}: current model refitted, held-out loss {cur_held:.4g}; testing {len(pool)} candidates")
        results: list[CandidateResult] = []
        analysis = residual_analysis(cases, _losses(cases, current)[1], lab) if rnd > 1 else analysis_before
        named = [n for n in pool if n != "data_driven_term"]
        ref_res = simulate(ref.config.replace(**current.changes()))
        # The round's null: the best model without a new effect that the round produced,
        # by held-out loss. Each candidate's fitted base with its effect switched off is one
        # (a candidate study that pins the slowing torque, say, is also a refit of the base);
        # judging against the strongest null keeps an optimiser's luck out of the evidence.
        null_h, null_bic, null_from = cur_held, cur_bic, "current model refitted"
        for name in named + (["data_driven_term"] if "data_driven_term" in pool else []):
            if name == "data_driven_term" and any(
                evidence_of(r.heldout_loss, null_h) >= ACCEPT_EVIDENCE and r.delta_bic + cur_bic - null_bic <= ACCEPT_DBIC for r in results
            ):
                log("  data_driven_term          skipped: a named effect clears the threshold")
                continue
            eq, brought = None, ()
            sname = check_study_name(f"diagnose-test-{test}-r{rnd}-{name}")
            if name == "data_driven_term":
                coeffs, eq = data_driven_coeffs(ref, ref_res, lab)
                seeded = Model(dict(current.base), {**current.effects, "data_driven_term": {"coeffs": coeffs}})
                cand, ref_loss = fit_candidate(ref, seeded, name, trials=max(trials // 2, 16), seed=seed, storage=storage, study_name=sname, progress=progress, studies=made)
            else:
                fixed = {}
                if name in ("angle_periodic_torque", "engagement_periodic_torque"):
                    harm = analysis["periodic_strength_by_harmonic"]
                    fixed = {"harmonic_per_rev": float(max(harm, key=harm.get))}
                # the effects it requires that the model lacks come with it (from their "off")
                brought = missing_requires(name, current.effects)
                start = Model(dict(current.base), {**current.effects, **{r: {} for r in brought}})
                guess = initial_guess(ref, ref_res, lab, name, fixed)
                cand, ref_loss = fit_candidate(ref, start, name, trials=trials, seed=seed, storage=storage, study_name=sname, fixed=fixed, guess=guess, progress=progress, studies=made)
            hm, _ = _losses(held, cand)
            h = heldout_loss(hm)
            b = _bic_of(cases, cand) - cur_bic  # relative to the current model for now
            off = Model(dict(cand.base), {k: v for k, v in cand.effects.items() if k != name and k not in brought})
            h_off = heldout_loss(_losses(held, off)[0])
            if h_off < null_h:
                null_h, null_bic, null_from = h_off, _bic_of(cases, off), f"{name} switched off"
            results.append(CandidateResult(name, cand, ref_loss, h, 0.0, b, equation=eq, brought=brought))
            log(f"  {name:24s} held-out loss {h:.4g} (its base alone {h_off:.4g})")
        log(f"  null: {null_from}, held-out loss {null_h:.4g}")
        for r in results:
            r.evidence = evidence_of(r.heldout_loss, null_h)
            r.delta_bic = r.delta_bic + cur_bic - null_bic
            log(f"  {r.name:24s} evidence {r.evidence:+.3f}  dBIC {r.delta_bic:+9.1f}")
        # the strongest candidate that clears both bars (or, if none does, the strongest)
        passing = [r for r in results if r.evidence >= ACCEPT_EVIDENCE and r.delta_bic <= ACCEPT_DBIC and _adds_to_brought(r, results)]
        best = max(passing or results, key=lambda r: r.evidence)
        ok = bool(passing)
        best.accepted = ok
        for r in results:
            d = r.as_report()
            d["round"] = rnd
            all_cands.append(d)
        rounds.append({"round": rnd, "heldout_loss_before": null_h, "null": null_from, "best": best.name, "accepted": ok})
        if not ok:
            log(f"  best candidate {best.name} does not clear the threshold (evidence >= {ACCEPT_EVIDENCE}, dBIC <= {ACCEPT_DBIC})")
            break
        accepted.extend([*best.brought, best.name])
        current = best.model
        cur_held = best.heldout_loss
        cur_bic = _bic_of(cases, current)
        for e in (*best.brought, best.name):
            log(f"  accepted {e}: " + ", ".join(f"{k} = {v:.4g}" for k, v in current.effects[e].items() if not isinstance(v, dict)))
    if not accepted:
        log("no missing effect found")
        current = base_model  # nothing added: "after" is the base fit
    before_m, _ = _losses(cases, base_model)
    after_m, after_res = _losses(cases, current)
    rows = [
        {"test": c.test, "series": c.series, "before": {k: b[k] for k in METRICS}, "after": {k: a[k] for k in METRICS},
         "vert_torque_rms_Nm": {"before": b["vert_torque_rms_Nm"], "after": a["vert_torque_rms_Nm"]}}
        for c, b, a in zip(cases, before_m, after_m, strict=True)
    ]
    sb, sa = series_summary(rows, "before"), series_summary(rows, "after")
    return {
        "reference_test": test,
        "accepted": accepted,
        "message": None if accepted else "no missing effect found",
        "final_model": {"base": current.base, "effects": current.effects},
        "base_fit": fr.fitted,
        "candidates": all_cands,
        "rounds": rounds,
        "reference_check": ref_check,
        "thresholds": {"evidence": ACCEPT_EVIDENCE, "delta_bic": ACCEPT_DBIC},
        "residual_analysis": {"before": analysis_before, "after": residual_analysis(cases, after_res, lab)},
        "tests": rows,
        "summary": {s: {"before": sb[s], "after": sa[s]} for s in sb},
        **({"left_out": {str(n): why for n, why in left_out.items()}} if left_out else {}),
        "wall_time_s": time.perf_counter() - t0,
        "_cases": cases,
        "_models": (base_model, current),
        "_studies": made,
    }


def _adds_to_brought(r: CandidateResult, results: Sequence[CandidateResult]) -> bool:
    """A candidate tried with the effects it requires must also clear both bars against
    each of those effects tried alone in the round (its own effect adds evidence), or an
    axial load alone would be named with a friction it does not need."""
    alone = {x.name: x for x in results if not x.brought}
    for e in r.brought:
        a = alone.get(e)
        if a is not None and not (evidence_of(r.heldout_loss, a.heldout_loss) >= ACCEPT_EVIDENCE
                                  and r.delta_bic - a.delta_bic <= ACCEPT_DBIC):
            return False
    return True


def diagnose_plots(rep: dict[str, Any], lab: Lab, outdir: Path) -> list[Path]:
    """Residuals before/after, torque against wrap angle for measured and both models, the
    evidence of each candidate, residual correlations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from capper_tune.plots import save_figure

    outdir.mkdir(parents=True, exist_ok=True)
    cases: list[Case] = rep["_cases"]
    base, final = rep["_models"]
    paths: list[Path] = []
    res_b = _run(cases, base)
    res_a = _run(cases, final)
    chans = [("torque_Nm", "rotational torque [Nm]"), ("wrap_deg", "wrap angle [deg]"), ("speed_rpm", "head speed [rpm]"),
             ("vert_torque_Nm", "vertical torque [Nm]"), ("height_mm", "vertical position [mm]")]
    fig, axs = plt.subplots(len(chans), 2, figsize=(13, 15), sharex="col")
    for j, (label, results) in enumerate((("before (base fit)", res_b), ("after (with accepted effects)", res_a))):
        for c, r in zip(cases, results, strict=True):
            if isinstance(r, Exception):
                continue
            cm, em = c.measured
            cs, _ = sim_comparison(r)
            m = (cm["t_s"] >= em.t_rot_start_s) & (cm["t_s"] <= em.t_stop_s + 0.05)
            t = cm["t_s"][m].to_numpy()
            for i, (col, yl) in enumerate(chans):
                d = np.interp(t, cs["t_s"], cs[col]) - cm[col][m].to_numpy()
                axs[i, j].plot(t - em.t_contact_s, d, lw=0.6, color="C0" if c.series == "low" else "C3", alpha=0.6)
                axs[i, j].set_ylabel(f"sim - meas\n{yl}", fontsize=8)
        axs[0, j].set_title(label)
        axs[-1, j].set_xlabel("time since contact [s] (blue: low series, red: high)")
    for ax in axs.flat:
        ax.grid(alpha=0.3)
    paths.append(save_figure(fig, outdir / "residuals_time.png", dpi=100))

    from capper_tune.identify.metrics import torque_angle_curve

    show = [c for c in cases if c.test == rep["reference_test"]] + [c for c in cases if c.series != cases[0].series][:1]
    show += [c for c in cases if c.series == cases[0].series and c.test != rep["reference_test"]][:1]
    fig, axs = plt.subplots(1, len(show), figsize=(6 * len(show), 4.5))
    for ax, c in zip(np.atleast_1d(axs), show, strict=True):
        for lbl, results, style in (("measured", None, "k-"), ("base fit", res_b, "C0-"), ("with effects", res_a, "C1-")):
            if results is None:
                cf, ev = c.measured
            else:
                r = results[cases.index(c)]
                if isinstance(r, Exception):
                    continue
                cf, ev = sim_comparison(r)
            cur = torque_angle_curve(cf, ev)
            ax.plot(cur.index * 5.0 + 2.5, cur.to_numpy(), style, label=lbl, lw=1.2)
        ax.set_title(f"test {c.test} ({c.series})")
        ax.set_xlabel("wrap angle [deg]")
        ax.set_ylabel("rotational torque [Nm]")
        ax.grid(alpha=0.3)
        ax.legend()
    paths.append(save_figure(fig, outdir / "torque_vs_angle.png", dpi=110))

    fig, axs = plt.subplots(1, 2, figsize=(13, 4.5))
    cands = rep["candidates"]
    labels = [f"r{c['round']} {c['name']}" for c in cands]
    ev = [c["evidence"] for c in cands]
    colors = ["C2" if c["accepted"] else "C7" for c in cands]
    axs[0].barh(labels, ev, color=colors)
    axs[0].axvline(ACCEPT_EVIDENCE, color="r", ls="--", label=f"threshold {ACCEPT_EVIDENCE}")
    axs[0].set_xlabel("evidence: drop of the typical held-out loss")
    axs[0].legend()
    axs[1].barh(labels, [c["delta_bic"] for c in cands], color=colors)
    axs[1].axvline(ACCEPT_DBIC, color="r", ls="--", label=f"threshold {ACCEPT_DBIC}")
    axs[1].set_xlabel("delta BIC against the null, all tests")
    axs[1].set_xscale("symlog")
    axs[1].legend()
    paths.append(save_figure(fig, outdir / "evidence.png", dpi=110))

    corr = rep["residual_analysis"]["before"]["torque_residual_correlation"]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.barh(list(corr), list(corr.values()))
    ax.set_xlabel("correlation with the torque residual (base fit, all tests)")
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, outdir / "residual_correlations.png", dpi=110))
    return paths


def diagnose_command(a: argparse.Namespace) -> int:
    lab = load_lab(a.data)
    lab.plan.row(a.test)
    report_path = check_output(a.report or f"out/diagnose-test-{a.test}/report.json", [lab.root], "--report")
    plots_dir = Path(a.plots or f"out/diagnose-test-{a.test}/plots")
    check_output(plots_dir / "x.png", [lab.root], "--plots")
    artifacts = artifact_dir(a.storage, getattr(a, "artifacts", None))
    check_output(artifacts / "x", [lab.root], "--artifacts")
    if a.max_effects < 0:
        raise InputError("must be >= 0", key="--max-effects")
    rep = run_diagnose(lab, a.test, max_effects=a.max_effects, trials=a.trials or DEFAULT_TRIALS, seed=a.seed, storage=a.storage)
    _print_table(rep["tests"], rep["summary"])
    plots = diagnose_plots(rep, lab, plots_dir)
    for p in plots:
        print(f"wrote plot: {p}")
    out = {k: v for k, v in rep.items() if not k.startswith("_")}
    write_text(report_path, json.dumps(_clean(out), indent=2))
    print(f"wrote report: {report_path}")
    from capper_tune.identify.diagnose.notes import publish_diagnose

    publish_diagnose(_clean(out), rep["_studies"], plots, artifacts=artifacts, report_path=report_path)
    return 0
