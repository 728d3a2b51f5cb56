"""The delete-a-fold jackknife of a campaign diagnose's parameters over tests (item 4 of
:mod:`capper_tune.identify.campaign_diagnose`): the K fold refits of the cross-validation
are K estimates, each without one fold's tests; their spread gives the covariance, the
95 % intervals, the correlation matrix and the parameter draws of the predictions."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from capper_tune.identify.campaign import BOUND_MARGIN, FitOutcome

__all__ = ["Jackknife"]


def _is_circular(name: str) -> bool:
    """Whether the searched parameter ``<effect>.<param>`` is an angle on the whole circle."""
    from capper_tune.twin.effects import EFFECTS

    if "." not in name:
        return False
    e, p = name.split(".", 1)
    spec = EFFECTS.get(e)
    return bool(spec and any(q.name == p and q.circular for q in spec.params))


@dataclass
class Jackknife:
    """The delete-a-fold jackknife of a model's parameters (module docstring, item 4):
    in the searched coordinates (the log of a log parameter)."""

    names: list[str]
    logs: np.ndarray
    center: np.ndarray  # the full fit's optimum, searched coordinates
    cov: np.ndarray
    k: int

    circular: np.ndarray | None = None  # angles whose range is the whole circle

    @classmethod
    def of(cls, full: FitOutcome, folds: Sequence[FitOutcome], space: Mapping[str, tuple]) -> Jackknife:
        names = list(full.shared)
        logs = np.array([bool(space[n][2]) if len(space[n]) > 2 else False for n in names])
        circ = np.array([_is_circular(n) for n in names], dtype=bool)

        def coords(p: Mapping[str, float]) -> np.ndarray:
            x = np.array([p[n] for n in names], dtype=np.float64)
            return np.where(logs, np.log(np.maximum(x, 1e-300)), x)

        center = coords(full.shared)
        th = np.array([coords(f.jackknife_shared if getattr(f, "jackknife_shared", None) else f.shared) for f in folds])
        # an angle's estimates on the branch nearest the full fit's (3.1 and -3.1 rad are 0.08 apart)
        th = np.where(circ, center + np.remainder(th - center + math.pi, 2 * math.pi) - math.pi, th)
        k = len(folds)
        d = th - th.mean(axis=0)
        cov = (k - 1) / k * d.T @ d
        return cls(names, logs, center, cov, k, circ)

    def intervals(self, space: Mapping[str, tuple]) -> dict[str, dict[str, Any]]:
        from scipy.stats import t as student

        q = float(student.ppf(0.975, self.k - 1))
        out = {}
        for j, n in enumerate(self.names):
            lo_b, hi_b = float(space[n][0]), float(space[n][1])
            sd = math.sqrt(max(self.cov[j, j], 0.0))
            lo, hi = self.center[j] - q * sd, self.center[j] + q * sd
            if self.circular is not None and self.circular[j]:
                # no bound on a circle: pinned unless the interval takes in half of it
                inside = hi - lo < math.pi
                val = self.center[j]
            elif self.logs[j]:
                m = BOUND_MARGIN * math.log(hi_b / lo_b)
                inside = lo > math.log(lo_b) + m and hi < math.log(hi_b) - m
                lo, hi, val = math.exp(lo), math.exp(hi), math.exp(self.center[j])
            else:
                m = BOUND_MARGIN * (hi_b - lo_b)
                inside = lo > lo_b + m and hi < hi_b - m
                val = self.center[j]
            key = n if "." in n else f"base.{n}"
            out[key] = {"value": val, "lo95": lo, "hi95": hi, "identifiable": bool(inside),
                        "method": f"delete-a-fold jackknife over tests ({self.k} folds), t(0.975, {self.k - 1}) = {q:.3g}"
                                  + (", on the log" if self.logs[j] else "")}
        return out

    def correlation(self) -> dict[str, Any]:
        sd = np.sqrt(np.maximum(np.diag(self.cov), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = self.cov / np.outer(sd, sd)
        return {"names": self.names, "matrix": [[float(c) if math.isfinite(c) else None for c in row] for row in corr],
                "method": f"delete-a-fold jackknife covariance over {self.k} folds (log parameters on their log)"}

    def draw(self, center: Mapping[str, float], space: Mapping[str, tuple], n: int, rng: np.random.Generator) -> list[dict[str, float]]:
        """``n`` parameter sets from N(center, cov) in the searched coordinates, clipped to the
        bounds (an angle on the whole circle wrapped onto it first)."""
        return self.draw_scored(center, space, n, rng)[0]

    def draw_scored(self, center: Mapping[str, float], space: Mapping[str, tuple], n: int, rng: np.random.Generator
                    ) -> tuple[list[dict[str, float]], np.ndarray]:
        """:meth:`draw`'s ``n`` parameter sets, and each one's squared Mahalanobis
        distance from ``center`` before the clip (on the covariance's own span: the
        jackknife of K folds has rank K - 1 at most), the proposal density of an
        importance weight."""
        c = np.array([center[nm] for nm in self.names], dtype=np.float64)
        c = np.where(self.logs, np.log(np.maximum(c, 1e-300)), c)
        lam, vec = np.linalg.eigh(self.cov)
        keep = lam > 1e-12 * max(float(np.max(lam)), 0.0) if lam.size and np.max(lam) > 0 else np.zeros(len(lam), dtype=bool)
        z = rng.standard_normal((n, int(np.sum(keep))))
        x = c + (z * np.sqrt(lam[keep])) @ vec[:, keep].T
        x = np.where(self.logs, np.exp(x), x)
        if self.circular is not None:
            x = np.where(self.circular, np.remainder(x + math.pi, 2 * math.pi) - math.pi, x)
        lo = np.array([float(space[nm][0]) for nm in self.names])
        hi = np.array([float(space[nm][1]) for nm in self.names])
        x = np.clip(x, lo, hi)
        return [dict(zip(self.names, map(float, row), strict=True)) for row in x], np.sum(z * z, axis=1)
