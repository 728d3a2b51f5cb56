"""Measure the campaign diagnose on campaigns with a known answer (``truth.json``), such as
``../shared/campaigns``: run ``capper-tune diagnose --tests all`` on each (or reuse its
report), then print a markdown table of the effect named and each fitted size against the
planted one, and of the samples' alphas against the planted ones.

    python scripts/shared_campaigns.py ../shared/campaigns [--out out/shared] [--reuse] [--only seal,null]

This is a measuring tool, not part of the method: the map from a truth file's keys to
the library's parameters below is what a person reading both would write down. Nothing
in ``python/capper_tune`` reads a truth file.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

#: truth key -> (effects that express it, their parameter, factor from the truth's unit to the parameter's)
TRUTH_MAP: dict[str, tuple[tuple[str, ...], str, float]] = {
    "coulomb_extra": (("coulomb_friction", "engaged_friction"), "torque_Nm", 1.0),
    "visc_cap": (("engaged_viscous_friction", "viscous_friction"), "b_Nms_per_rad", 1.0),
    # "peak of a torque periodic in the wrap angle": the crest of m + A sin(...), the mean
    # part plus the amplitude (the angle-locked form has no mean part)
    "ripple_amp": (("engagement_periodic_torque", "angle_periodic_torque"), "amplitude_Nm+mean_Nm", 1.0),
    "ripple_n": (("engagement_periodic_torque", "angle_periodic_torque"), "harmonic_per_rev", 1.0),
    "topload_mu_r": (("top_load_friction", "compression_friction"), "mu_r_m", 1.0),
    "topload_F0": (("axial_load", "top_load_friction"), "preload_N", 1.0),
    "topload_k": (("axial_load", "top_load_friction"), "stiffness_N_per_m", 1000.0),  # N/mm -> N/m
}
FRICTION_LIKE = ("friction", "viscous", "coulomb")


def diagnose(args: list[str], rep: Path, reuse: bool) -> dict:
    """``capper-tune diagnose ARGS --report REP`` (its log beside the report), unless
    ``reuse`` and REP exists; the report."""
    if not (reuse and rep.is_file()):
        cmd = [sys.executable, "-m", "capper_tune.cli", "diagnose", *args, "--report", str(rep)]
        print("running:", " ".join(cmd), f"(its log: {rep.parent / 'diagnose.log'})", flush=True)
        rep.parent.mkdir(parents=True, exist_ok=True)
        with open(rep.parent / "diagnose.log", "w") as log:
            subprocess.run(cmd, check=True, stdout=log)
    return json.loads(rep.read_text())


def run(camp: Path, out: Path, reuse: bool) -> dict:
    args = ["--tests", "all", "--data", str(camp), "--storage", f"sqlite:///{(out / (camp.name + '.db')).resolve()}"]
    return diagnose(args, out / camp.name / "report.json", reuse)


def _pearson(a: list[float], b: list[float]) -> float:
    n = len(a)
    ma, mb = sum(a) / n, sum(b) / n
    sa = math.sqrt(sum((x - ma) ** 2 for x in a))
    sb = math.sqrt(sum((y - mb) ** 2 for y in b))
    return sum((x - ma) * (y - mb) for x, y in zip(a, b, strict=True)) / (sa * sb) if sa > 0 and sb > 0 else float("nan")


def _fitted(eff: dict, effs: tuple[str, ...], param: str) -> float | None:
    """The fitted value of ``param`` in the first of ``effs`` the model has; "a+b" is the
    sum of the parameters of that effect (those it lacks count 0, the first it must have)."""
    parts = param.split("+")
    for e in effs:
        if e in eff and parts[0] in eff[e]:
            return sum(float(eff[e].get(q, 0.0)) for q in parts)
    return None


def rows(camp: Path, rep: dict) -> list[str]:
    truth = json.loads((camp / "truth.json").read_text())
    planted = truth.get("planted") or {}
    acc = rep["accepted"]
    eff = rep["final_model"]["effects"]
    out = []
    named = ", ".join(acc) or "nothing"
    if not planted:
        bad = [e for e in acc if any(w in e for w in FRICTION_LIKE)]
        out.append(f"| {camp.name} | none | {named} | | | {'ok' if not bad else 'friction-like named: ' + ', '.join(bad)} |")
    for key, val in planted.items():
        effs, param, factor = TRUTH_MAP.get(key, ((), "", 1.0))
        want = float(val) * factor
        got = _fitted(eff, effs, param)
        if got is None:
            out.append(f"| {camp.name} | {key} = {val} | {named} | not fitted | | missed |")
            continue
        rel = (got - want) / want if want else float("nan")
        out.append(f"| {camp.name} | {key} = {val} | {named} | {got / factor:.4g} | {100 * rel:+.0f} % | {'ok' if abs(rel) <= 0.2 else 'off'} |")
    samples = {int(s["test"]): float(s["alpha"]) for s in truth.get("samples", [])}
    fitted = {int(t): float(v["alpha"]) for t, v in rep["final_model"]["samples"].items()}
    common = sorted(set(samples) & set(fitted))
    if len(common) > 2:
        a, b = [fitted[t] for t in common], [samples[t] for t in common]
        out.append(f"| {camp.name} | alphas | r = {_pearson(a, b):.2f} | mean {sum(a) / len(a):.3f} | planted mean {sum(b) / len(b):.3f} | |")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--out", type=Path, default=Path("out/shared"))
    ap.add_argument("--reuse", action="store_true", help="reuse an existing report")
    ap.add_argument("--only", default=None, help="comma-separated campaign names")
    a = ap.parse_args()
    camps = sorted(p for p in a.root.iterdir() if (p / "truth.json").is_file())
    if a.only:
        keep = set(a.only.split(","))
        camps = [c for c in camps if c.name in keep]
    table = ["| campaign | planted | named | fitted | error | verdict |", "|---|---|---|---|---|---|"]
    for c in camps:
        table += rows(c, run(c, a.out, a.reuse))
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
