"""What a job found, as a small document: headings, paragraphs, tables.

The same :class:`Doc` becomes the study note (Markdown, :meth:`Doc.markdown`, shown by
optuna-dashboard) and the body of ``report.html`` (:mod:`capper_tune.report_html`). One
builder per job reads its JSON report: :func:`fit_doc`, :func:`diagnose_doc`,
:func:`sweep_doc`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Doc", "campaign_doc", "diagnose_doc", "fit_doc", "sweep_doc"]

#: before/after metrics: key -> label
METRIC_LABELS = {
    "final_angle_error_deg": "final angle [deg]",
    "closure_time_error_ms": "closure time [ms]",
    "torque_angle_rms_Nm": "torque vs angle RMS [Nm]",
    "vertical_position_rms_mm": "vertical position RMS [mm]",
    "speed_rms_rpm": "speed RMS [rpm]",
}


def fmt(v: Any, digits: int = 4) -> str:
    """A number to ``digits`` significant digits; None/NaN as a dash."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


@dataclass
class Doc:
    """Blocks in order: ``("h", text)``, ``("p", text)``, ``("table", header, rows)``."""

    title: str
    blocks: list[tuple[Any, ...]] = field(default_factory=list)

    def h(self, text: str) -> Doc:
        self.blocks.append(("h", text))
        return self

    def p(self, text: str) -> Doc:
        self.blocks.append(("p", text))
        return self

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Doc:
        self.blocks.append(("table", [str(h) for h in header], [[fmt(c) for c in r] for r in rows]))
        return self

    def markdown(self) -> str:
        """The note: ``# title``, ``## heading``, paragraphs, pipe tables."""
        out = [f"# {self.title}", ""]
        for b in self.blocks:
            if b[0] == "h":
                out += [f"## {b[1]}", ""]
            elif b[0] == "p":
                out += [b[1], ""]
            else:
                _, header, rows = b
                out.append("| " + " | ".join(_md_cell(h) for h in header) + " |")
                out.append("|" + "|".join("---" for _ in header) + "|")
                out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows]
                out.append("")
        return "\n".join(out)


def _md_cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ")


def _before_after(doc: Doc, summary: Mapping[str, Mapping[str, Mapping[str, float]]], title: str) -> None:
    series = [s for s in summary if s != "all"] + (["all"] if "all" in summary else [])
    header = ["mean |error|"] + [f"{s} {w}" for s in series for w in ("before", "after")]
    rows = []
    for k, label in METRIC_LABELS.items():
        if all(k in summary[s]["before"] for s in series):
            rows.append([label] + [summary[s][w][k] for s in series for w in ("before", "after")])
    doc.h(title).table(header, rows)


def _per_test(doc: Doc, tests: Sequence[Mapping[str, Any]] | None) -> None:
    """simulation - measurement per test, before and after, for the three fitted metrics."""
    if not tests:
        return
    keys = ["final_angle_error_deg", "closure_time_error_ms", "torque_angle_rms_Nm"]
    doc.h("per test (simulation - measurement)")
    doc.table(["test", "series"] + [f"{METRIC_LABELS[k]} {w}" for k in keys for w in ("before", "after")],
              [[t["test"], t["series"]] + [t[w].get(k) for k in keys for w in ("before", "after")] for t in tests])


def _reference(doc: Doc, rc: Mapping[str, Any] | None) -> None:
    if not rc:
        return
    o = rc["others"]
    doc.p(f"Reference check (measurements only): test {rc['test']} seats {rc['seat_angle_deg']:.1f} deg after engagement, "
          f"{rc['seat_angle_z']:+.1f} sd from the other {rc['series']} tests ({o['seat_angle_deg']['mean']:.1f} "
          f"+- {o['seat_angle_deg']['sd']:.1f} deg); "
          + ("an atypical sample." if rc.get("atypical") else "a typical sample.")
          + " Most typical: " + ", ".join(f"{s} test {v['most_typical_test']}" for s, v in rc.get("series_stats", {}).items()) + ".")


def _values_table(doc: Doc, values: Mapping[str, float], nominal: Mapping[str, float] | None, intervals: Mapping[str, Any] | None,
                  nominal_label: str = "nominal") -> None:
    header = ["parameter", "fitted"] + ([nominal_label] if nominal else []) + (["interval"] if intervals else [])
    rows = []
    for k, v in values.items():
        r: list[Any] = [k, v]
        if nominal:
            r.append(nominal.get(k))
        if intervals:
            iv = intervals.get(k)
            r.append(f"[{fmt(iv[0])}, {fmt(iv[1])}]" if iv else "-")
        rows.append(r)
    doc.table(header, rows)


def fit_doc(rep: Mapping[str, Any], plots_note: str = "") -> Doc:
    """The fit's summary from its report (``capper-tune fit``)."""
    st = rep["study"]
    doc = Doc(f"fit on test {rep['reference_test']}")
    doc.p(f"Reference test: **{rep['reference_test']}**. Study `{st['name']}`: {st['trials']} trials, "
          f"{st.get('sampler', '')}, best loss {fmt(st.get('best_loss'))}. The loss is a sum of squared normalised errors on the "
          "reference test; a run that misses an event (no closure) costs 1e4 per missing term, so in the history plot choose "
          "the user attribute `log10_loss` as the target, or switch on \"Log y scale\".")
    doc.h("fitted values")
    _values_table(doc, rep["fitted"], rep.get("nominal"), rep.get("intervals"))
    if rep.get("measured_settings"):
        doc.h("measured on the reference trace (not fitted)")
        doc.table(["setting", "value"], list(rep["measured_settings"].items()))
    sc = rep.get("switching_check")
    if sc:
        doc.h(f"switching check on test {sc['test']}")
        doc.table(["metric", "averaged", "switching"], [[k, sc["averaged"].get(k), v] for k, v in sc["switching"].items()])
    if rep.get("summary"):
        _before_after(doc, rep["summary"], "before (nominal) / after (fitted), all tests")
        _reference(doc, rep.get("reference_check"))
        _per_test(doc, rep.get("tests"))
    if plots_note:
        doc.p(plots_note)
    return doc


def campaign_doc(rep: Mapping[str, Any], plots_note: str = "") -> Doc:
    """The campaign fit's or campaign diagnose's summary from its report (``capper-tune fit
    --tests SPEC``, ``capper-tune diagnose --tests SPEC``)."""
    fm, st, cv = rep["final_model"], rep["study"], rep["cv"]
    diag = rep.get("kind") == "diagnose-tests"
    doc = Doc(f"campaign {'diagnose' if diag else 'fit'} on tests {rep['tests_spec']}")
    budget = f", {st['trials_per_fit']} trials per fit ({st['sampler']})" if "trials_per_fit" in st else ""
    doc.p(f"Tests fitted: {', '.join(str(t) for t in rep['tests_fitted'])}"
          + (f"; left out: {', '.join(f'{k} ({v})' for k, v in rep['left_out'].items())}" if rep.get("left_out") else "")
          + f". Study `{st['name']}`{budget}. Every machine parameter is "
          "shared by the tests; each cap sample has its own alpha from a population whose mean and spread are estimated.")
    if diag:
        acc = rep.get("accepted") or []
        doc.p("Accepted effects: " + (", ".join(f"**{a}**" for a in acc) if acc else "none") + f". {rep['method']['acceptance']}.")
        doc.h("candidates (Delta BIC over all tests; held-out loss where cross-validated)")
        doc.table(["round", "effect", "with", "Delta BIC", "held-out loss", "identifiable", "accepted"],
                  [[c["round"], c["effect"], "+".join(c["with"]), c["delta_bic"], c["heldout_loss"], c["identifiable"], c["accepted"]]
                   for c in rep.get("candidates", [])])
    doc.h("shared parameters and population (95 % intervals)")
    doc.table(["parameter", "value", "lo95", "hi95", "identifiable"],
              [[k, u["value"], u["lo95"], u["hi95"], u["identifiable"]] for k, u in rep["uncertainty"].items()]
              + [["population.alpha_sd", fm["population"]["alpha_sd"], None, None, None]])
    doc.p(f"Intervals: {rep['method']['intervals_shared']}.")
    doc.h(f"cross-validation ({cv['folds']} folds by test)")
    doc.p(f"Typical held-out loss: before (nominal) {fmt(cv['heldout_loss_before'])}, after {fmt(cv['heldout_loss_after'])}; "
          "each test predicted by the fold that did not see it, at the population's mean alpha.")
    _before_after(doc, {s: {"before": v["before"], "after": v["after"]} for s, v in rep["summary"].items()},
                  "before (nominal) / after (cross-validated), per series")
    doc.h("predictions with 90 % intervals")
    doc.p(f"Interval: {rep['method']['interval90']}. Coverage: "
          + "; ".join(f"{k} {fmt(None if c['coverage'] is None else 100 * c['coverage'], 3)} % of {c['n']} tests "
                      f"(mean width {fmt(c['mean_width'], 3)})" for k, c in rep["interval_coverage"].items()) + ".")
    rows = []
    for r in rep["tests"]:
        fa, ct = r["interval90"]["final_wrap_angle_deg"], r["interval90"]["closure_time_ms"]
        rows.append([r["test"], r["series"], r["fold"], r["alpha"], r["measured"]["final_wrap_angle_deg"], f"[{fmt(fa[0])}, {fmt(fa[1])}]",
                     r["measured"]["closure_time_ms"], f"[{fmt(ct[0])}, {fmt(ct[1])}]"])
    doc.table(["test", "series", "fold", "alpha_i", "final angle [deg]", "90 % interval", "closure time [ms]", "90 % interval"], rows)
    if rep.get("free_spin"):
        _free_spin(doc, rep["free_spin"])
    if plots_note:
        doc.p(plots_note)
    return doc


def _free_spin(doc: Doc, fs: Mapping[str, Any]) -> None:
    """The free-spin check (:mod:`capper_tune.identify.free_spin`) of the base and the final model."""
    doc.h("free spin before contact: the torque the twin lacks, by head speed")
    rows = []
    for model, c in fs.items():
        for b in c["by_speed"]:
            rows.append([model, b["speed_rad_s"], b["tests"], b["missing_Nm"]])
    doc.table(["model", "head speed [rad/s]", "tests", "missing torque [Nm]"], rows)

    def iv(d: Mapping[str, float] | None) -> str:
        return "-" if d is None else f"{fmt(d['value'])} [{fmt(d['lo95'])}, {fmt(d['hi95'])}]"

    doc.table(["model", "dry friction T_c [Nm], 95 %", "viscous drag b [Nm s/rad], 95 %", "reading"],
              [[m, iv(c["coulomb_Nm"]), iv(c["viscous_Nms_per_rad"]), c["reading"]] for m, c in fs.items()])


def diagnose_doc(rep: Mapping[str, Any], plots_note: str = "") -> Doc:
    """The diagnose's summary from its report (``capper-tune diagnose``)."""
    doc = Doc(f"diagnose from test {rep['reference_test']}")
    acc = rep.get("accepted") or []
    doc.p(f"Reference test: **{rep['reference_test']}**. Accepted effects: "
          + (", ".join(f"**{a}**" for a in acc) if acc else "none (" + (rep.get("message") or "no missing effect found") + ")")
          + f". A candidate is accepted with evidence >= {rep['thresholds']['evidence']} and dBIC <= {rep['thresholds']['delta_bic']}.")
    doc.h("candidates (evidence: drop of the typical held-out loss against the round's null)")
    doc.table(["round", "effect", "accepted", "evidence", "dBIC", "held-out loss", "reference loss", "parameters"],
              [[c["round"], c["name"], c["accepted"], c["evidence"], c["delta_bic"], c["heldout_loss"], c["ref_loss"],
                ", ".join(f"{k} = {fmt(v)}" for k, v in [*((f"{e}.{k}", v) for e, ps in c.get("with", {}).items() for k, v in ps.items()),
                                                     *c["params"].items()] if not isinstance(v, dict | list))]
               for c in rep.get("candidates", [])])
    fm = rep["final_model"]
    doc.h("final model")
    _values_table(doc, fm["base"], rep.get("base_fit"), rep.get("intervals"), nominal_label="base fit (no effects)")
    for eff, ps in fm["effects"].items():
        doc.table([f"{eff} parameter", "value"], [[k, v] for k, v in ps.items() if not isinstance(v, dict | list)])
    if rep.get("summary"):
        _before_after(doc, rep["summary"], "before (base fit) / after (accepted effects), all tests")
    _reference(doc, rep.get("reference_check"))
    _per_test(doc, rep.get("tests"))
    if plots_note:
        doc.p(plots_note)
    return doc


def sweep_doc(rep: Mapping[str, Any], plots_note: str = "") -> Doc:
    """The sweep's summary from its report (``capper-tune sweep``)."""
    spec = rep["spec"]
    tw = rep.get("twin", {})
    doc = Doc(f"sweep {spec.get('name', '')}")
    c = rep["counts"]
    doc.p(f"Twin from reference test **{tw.get('test', '-')}** ({tw.get('source', '')}). {c['recipes']} recipes x "
          f"{c['samples']} draws = {c['runs']} runs, {c['failed_runs']} failed. Objectives (all minimised): "
          + "; ".join(f"`{k}`: {v}" for k, v in rep["objectives"].items()) + ".")
    ad = rep.get("draws", {}).get("alpha")
    if ad:
        doc.p(f"Alpha draws ({ad.get('from', '')}): {ad.get('distribution', '')}.")
    rb = rep["robust_best"]
    doc.h("robust best recipe")
    if rb["count"]:
        b = rb["recipes"][0]
        doc.p(f"{rb['count']} recipes keep every draw inside the torque window; the best by mean cycle time, then angle "
              f"spread, is recipe {b['recipe']} (trial {fmt(b['trial'])}).")
        doc.table(["setting", "value"], list(b["settings"].items()))
        doc.table(["outcome", "mean", "sd"], [
            ["closure torque [Nm]", b["closure_torque_Nm"]["mean"], b["closure_torque_Nm"]["std"]],
            ["cycle time [s]", b["cycle_time_s"]["mean"], b["cycle_time_s"]["std"]],
            ["angle past engagement [deg]", b["angle_past_engagement_deg"]["mean"], b["angle_past_engagement_deg"]["std"]],
        ])
    else:
        doc.p(rb["message"] + ".")
    front = rep["pareto_front"]["recipes"]
    doc.h(f"Pareto front ({len(front)} recipes, cycle time against torque error)")
    objs = list(rep["objectives"])
    doc.table(["recipe", "trial", *objs, "in window"],
              [[r["recipe"], r["trial"], *[r["objectives"].get(o) for o in objs], r["in_window_fraction"]] for r in front[:20]])
    if plots_note:
        doc.p(plots_note)
    return doc
