"""Scoring a model in diagnose: the per-test metrics and loss, the typical held-out
loss, the evidence of a candidate, and the BIC over all tests.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from capper_tune.identify.cases import Case, case_metrics
from capper_tune.identify.metrics import METRICS, sim_comparison
from capper_tune.twin.sim import SimResult, simulate_batch

__all__ = ["ACCEPT_DBIC", "ACCEPT_EVIDENCE", "CandidateResult", "evidence_of"]



ACCEPT_EVIDENCE = 0.25
ACCEPT_DBIC = -10.0
DEFAULT_TRIALS = 240
BATCH = 8
DIAG_SCALES = {
    "final_angle_error_deg": 2.0,
    "closure_angle_rms_deg": 1.0,
    "torque_angle_rms_Nm": 0.03,
    "vert_torque_rms_Nm": 0.03,
    "slowing_torque_error_Nm": 0.02,
}
_R2D = 180.0 / math.pi


def vert_residual(case: Case, res: SimResult, step_s: float | None = None) -> np.ndarray:
    """Vertical-torque residual (sim - meas) over the measured capping window [Nm], taken
    relative to its mean over the 50 ms before contact. The reference level removes what
    the axial force cannot explain (a holding torque that differs from the nominal m g s),
    so the channel tests the axial reaction of the cap."""
    cm, em = case.measured
    cs, _ = sim_comparison(res)
    t = cm["t_s"].to_numpy()
    d = np.interp(t, cs["t_s"], cs["vert_torque_Nm"]) - cm["vert_torque_Nm"].to_numpy()
    pre = (t >= em.t_contact_s - 0.05) & (t < em.t_contact_s)
    m = (t >= em.t_contact_s) & (t <= em.t_stop_s)
    r = d[m] - (d[pre].mean() if pre.any() else 0.0)
    if step_s:
        k = max(int(round(step_s / max(np.median(np.diff(t)), 1e-6))), 1)
        r = r[::k]
    return r


#: the closure window reaches this far past the measured stop [s]
CLOSURE_TAIL_S = 0.05


def closure_angle_residual(case: Case, res: SimResult, step_s: float | None = None) -> np.ndarray:
    """Wrap-angle residual (sim - meas) [deg] from the measured slowing to 50 ms after the
    measured stop: the closure as a trajectory. It carries the closure timing (5 ms late at
    a closure speed of 30 rpm is 0.9 deg) without the ill-conditioning of the stop time:
    when the head creeps into its seat (a load that relaxes as the cap advances, such as a
    top load through a compliance), the time at which it comes within 0.5 deg of its final
    angle can move by hundreds of milliseconds for a fraction of a degree."""
    cm, em = case.measured
    cs, _ = sim_comparison(res)
    t = cm["t_s"].to_numpy()
    m = (t >= em.t_slowing_s) & (t <= em.t_stop_s + CLOSURE_TAIL_S)
    r = np.interp(t[m], cs["t_s"], cs["wrap_deg"]) - cm["wrap_deg"].to_numpy()[m]
    if step_s:
        k = max(int(round(step_s / max(np.median(np.diff(t)), 1e-6))), 1)
        r = r[::k]
    return r


def closure_angle_rms(case: Case, res: SimResult) -> float:
    """RMS of :func:`closure_angle_residual` [deg]."""
    r = closure_angle_residual(case, res)
    return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


def vert_torque_rms(case: Case, res: SimResult) -> float:
    """RMS of :func:`vert_residual` [Nm]."""
    r = vert_residual(case, res)
    return float(np.sqrt(np.mean(r * r))) if len(r) else float("nan")


def _torque_before(cf: pd.DataFrame, t: float, lead: float = 0.002) -> float:
    """Rotational torque ``lead`` before ``t``, interpolated on the 1 kHz log [Nm]. Taken
    just before the event: right after it the torque falls by a newton-metre within a
    millisecond, so any window reaching past it is biased."""
    if not math.isfinite(t):
        return float("nan")
    return float(np.interp(t - lead, cf["t_s"].to_numpy(), cf["torque_Nm"].to_numpy()))


def slowing_torque_error(case: Case, res: SimResult) -> float:
    """Torque at which the speed reference starts to drop, sim minus meas [Nm]: the
    observable of the slowing logic (threshold plus any latency)."""
    cs, es = sim_comparison(res)
    cm, em = case.measured
    return _torque_before(cs, es.t_slowing_s) - _torque_before(cm, em.t_slowing_s)


def diag_metrics(case: Case, res: SimResult) -> dict[str, float]:
    m = case_metrics(case, res)
    m["vert_torque_rms_Nm"] = vert_torque_rms(case, res)
    m["closure_angle_rms_deg"] = closure_angle_rms(case, res)
    m["slowing_torque_error_Nm"] = slowing_torque_error(case, res)
    return m


def diag_loss(m: Mapping[str, float]) -> float:
    return sum(1e4 if not math.isfinite(m[k]) else (m[k] / s) ** 2 for k, s in DIAG_SCALES.items())


def heldout_loss(ms: Sequence[Mapping[str, float]]) -> float:
    """The typical held-out loss: the geometric mean of (1 + L) over the held-out tests,
    minus 1. A geometric mean compares models by their per-test loss ratios, so neither a
    test whose loss is far off the scale (a base that mimics a missing effect can be
    hundreds of degrees off in the closure of another speed) nor one test flipping regime
    (the head seating during the slowing ramp or after it) outweighs the others; the 1 is
    the loss of errors at their resolution scales, below which ratios mean nothing."""
    return float(np.expm1(np.mean([np.log1p(min(diag_loss(m), 1e8)) for m in ms])))


def evidence_of(h_cand: float, h_cur: float) -> float:
    """1 - (1 + L_cand) / (1 + L_cur): the relative drop of the typical held-out loss."""
    return 1.0 - (1.0 + h_cand) / (1.0 + h_cur)


@dataclass
class Model:
    """A model variant: base parameters and the effects switched on."""

    base: dict[str, float]
    effects: dict[str, dict[str, Any]] = field(default_factory=dict)

    def changes(self) -> dict[str, Any]:
        return {**self.base, "effects": self.effects}

    @property
    def k(self) -> int:
        n = len(self.base)
        for name, p in self.effects.items():
            n += len(p.get("coeffs", {})) if name == "data_driven_term" else len(p)
        return n


@dataclass
class CandidateResult:
    name: str
    model: Model
    ref_loss: float
    heldout_loss: float
    evidence: float
    delta_bic: float
    accepted: bool = False
    equation: str | None = None
    #: effects the candidate requires that the model lacked, fitted with it (accepted with it)
    brought: tuple[str, ...] = ()

    def as_report(self) -> dict[str, Any]:
        d = {
            "name": self.name,
            "params": self.model.effects.get(self.name, {}),
            "base": self.model.base,
            "evidence": self.evidence,
            "delta_bic": self.delta_bic,
            "ref_loss": self.ref_loss,
            "heldout_loss": self.heldout_loss,
            "accepted": self.accepted,
        }
        if self.equation:
            d["equation"] = self.equation
        if self.brought:
            d["with"] = {r: self.model.effects.get(r, {}) for r in self.brought}
        return d


def _run(cases: Sequence[Case], model: Model) -> list[SimResult | Exception]:
    cfgs = [c.config.replace(**model.changes()) for c in cases]
    return simulate_batch(cfgs, "averaged", return_exceptions=True)


def _losses(cases: Sequence[Case], model: Model) -> tuple[list[dict[str, float]], list[SimResult | Exception]]:
    res = _run(cases, model)
    out = []
    for c, r in zip(cases, res, strict=True):
        out.append(dict.fromkeys((*METRICS, *DIAG_SCALES), float("nan")) if isinstance(r, Exception) else diag_metrics(c, r))
    return out, res


def residual_vector(case: Case, res: SimResult) -> np.ndarray:
    """Normalised residuals on the reference test for the information criterion."""
    from capper_tune.identify.metrics import torque_angle_curve

    cs, es = sim_comparison(res)
    cm, em = case.measured
    a, b = torque_angle_curve(cs, es), torque_angle_curve(cm, em)
    common = a.index.intersection(b.index)
    r_tq = (a[common] - b[common]).to_numpy() / 0.03
    r_v = vert_residual(case, res, step_s=0.01) / 0.03
    r_c = closure_angle_residual(case, res, step_s=0.01) / 1.0
    ev = np.array([(es.final_wrap_deg - em.final_wrap_deg) / 2.0, slowing_torque_error(case, res) / 0.02])
    v = np.concatenate([r_tq, r_v, r_c, ev])
    return np.where(np.isfinite(v), v, 100.0)


def bic(cases: Sequence[Case], results: Sequence[SimResult | Exception], k: int) -> float:
    """BIC of a model from the normalised residual vectors of all tests (the reference and
    the held-out ones): n ln(RSS/n) + k ln n. A failed run counts as residuals of 100."""
    parts = [np.full(50, 100.0) if isinstance(r, Exception) else residual_vector(c, r) for c, r in zip(cases, results, strict=True)]
    v = np.concatenate(parts)
    n = len(v)
    return float(n * math.log(max(float(np.sum(v * v)) / n, 1e-12)) + k * math.log(n))


def _bic_of(cases: Sequence[Case], model: Model) -> float:
    return bic(cases, _run(cases, model), model.k)
