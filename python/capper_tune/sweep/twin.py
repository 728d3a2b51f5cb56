"""The twin a sweep runs on: the reference test's config with the stored fit and the
accepted effects of a diagnose report (:func:`fitted_twin`), or with the model of a
campaign report, ``fit --tests`` / ``diagnose --tests`` (:func:`campaign_twin`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from capper_tune.errors import InputError
from capper_tune.io.campaign import Lab
from capper_tune.io.fingerprint import TWIN_REFERENCE, reference_digests
from capper_tune.studies import open_storage
from capper_tune.twin.config import Config, ModelSettings, characteristic_for_lab, config_for_test

__all__ = ["Twin", "campaign_twin", "fitted_twin", "read_campaign_report"]



# --------------------------------------------------------------------------------------
# the twin
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Twin:
    """The fitted twin a sweep runs on.

    Attributes
    ----------
    config : the reference test's config with the fitted parameters and accepted effects
    test : the reference test
    base : the fitted base parameters applied (``slowing_torque_Nm``, ``alpha``)
    effects : the accepted effects (empty for the base fit only)
    source : where the parameters came from, for the report
    alpha_std_rel : the relative spread of the alpha draws [-]: the tester's alpha spread
        relative to its mean, or for a campaign twin alpha_sd / alpha_mean
    set_slowing_torque_Nm : the reference test's slowing torque as set on the machine [Nm]
    population : a campaign twin's fitted population of cap samples, ``{"alpha_mean",
        "alpha_sd"}``, that the draws come from (None: the tester spread around the fitted
        alpha); see :meth:`draw_alpha`
    campaign : a campaign twin's bookkeeping from its report (``report``, ``tests_fitted``,
        ``measured_settings``, ``uncertainty``), for the report
    """

    config: Config
    test: int
    base: dict[str, float]
    effects: dict[str, Any]
    source: str
    alpha_std_rel: float
    set_slowing_torque_Nm: float
    population: dict[str, float] | None = None
    campaign: dict[str, Any] | None = None

    @property
    def alpha(self) -> float:
        return self.config.cap.alpha

    @property
    def slowing_scale(self) -> float:
        """The twin's slowing threshold per Nm set on the machine (fitted / set)."""
        return self.config.recipe.slowing_torque_Nm / self.set_slowing_torque_Nm

    def reference_recipe(self) -> dict[str, float]:
        """The reference test's recipe as set on the machine."""
        r = self.config.recipe
        return {"cam_speed_deg_s": r.cam_speed_deg_s, "gearing_factor": r.gearing_factor,
                "closure_speed_rpm": r.closure_speed_rpm, "slowing_torque_Nm": self.set_slowing_torque_Nm,
                "current_limit_rot_A": r.current_limit_rot_A, "rotation_start_cam_deg": r.rotation_start_cam_deg}

    def alpha_draw_sd(self, scale: float = 1.0) -> float:
        """The sd of the alpha draws before truncation (``scale``: the spec's
        ``spread.alpha_std_scale``)."""
        if self.population is not None:
            return float(scale * self.population["alpha_sd"])
        return float(scale * self.alpha_std_rel * self.alpha)

    def draw_alpha(self, rng: np.random.Generator, m: int, scale: float = 1.0) -> np.ndarray:
        """``m`` Monte Carlo draws of alpha.

        - A campaign twin: the fitted population N(alpha_mean, scale x alpha_sd), truncated
          to alpha > 0 (a draw at or below 0 is drawn again from the same generator).
        - Otherwise: normal around the fitted alpha, sd = scale x tester relative spread x
          alpha, clipped at 0.001 x alpha (as before campaign twins).
        """
        sd = self.alpha_draw_sd(scale)
        if self.population is None:
            return np.maximum(self.alpha + sd * rng.standard_normal(m), 1e-3 * self.alpha)
        mean = float(self.population["alpha_mean"])
        a = mean + sd * rng.standard_normal(m)
        bad = np.flatnonzero(a <= 0.0)
        while len(bad):  # mean > 0: each pass keeps at least half of them, on average
            a[bad] = mean + sd * rng.standard_normal(len(bad))
            bad = bad[a[bad] <= 0.0]
        return a

    def alpha_draws(self, scale: float = 1.0) -> dict[str, Any]:
        """What the alpha draws are, for the report and the notes."""
        sd = self.alpha_draw_sd(scale)
        if self.population is not None:
            mean = float(self.population["alpha_mean"])
            return {"from": "campaign population", "mean": mean, "sd": sd, "bounds": "truncated to alpha > 0 (redrawn)",
                    "distribution": f"N({mean:.4g}, {sd:.4g}), the fitted population of cap samples"
                                    + (f" (alpha_sd x spread.alpha_std_scale {scale:g})" if scale != 1.0 else "")
                                    + ", truncated to alpha > 0"}
        return {"from": "tester spread", "mean": self.alpha, "sd": sd, "bounds": "clipped at 0.001 x alpha",
                "distribution": f"N({self.alpha:.4g}, {sd:.4g}) around the fitted alpha, the tester's relative spread "
                                f"{100 * self.alpha_std_rel:.2f} % x spread.alpha_std_scale {scale:g}, clipped at 0.001 x alpha"}

    def draw_key(self) -> tuple[Any, ...]:
        """What the draws depend on besides the spec and the run dict (the checkpoint key;
        empty for the tester spread, so those keys are as before campaign twins)."""
        if self.population is None:
            return ()
        return ("population", "truncated>0", float(self.population["alpha_mean"]), float(self.population["alpha_sd"]))

    def describe(self) -> dict[str, Any]:
        d = {"test": self.test, "source": self.source, "base": self.base, "effects": self.effects,
             "alpha": self.alpha, "alpha_std_rel": self.alpha_std_rel,
             "slowing_torque_set_Nm": self.set_slowing_torque_Nm,
             "slowing_torque_model_Nm": self.config.recipe.slowing_torque_Nm,
             "alpha_draws": self.alpha_draws()}
        if self.population is not None:
            d["population"] = dict(self.population)
        if self.campaign is not None:
            d["campaign"] = dict(self.campaign)
        return d


def make_twin(lab: Lab, test: int, base: Mapping[str, float], effects: Mapping[str, Any] | None = None,
              *, reference: Config | None = None, source: str = "given") -> Twin:
    """A twin from explicit parameters (``reference`` defaults to the nominal test config)."""
    ref = reference if reference is not None else config_for_test(lab, test)
    changes: dict[str, Any] = dict(base)
    if effects:
        changes["effects"] = dict(effects)
    cfg = ref.replace(**changes)
    ch = characteristic_for_lab(lab)  # its alphas are normalised to a mean of 1
    return Twin(cfg, test, {k: float(v) for k, v in base.items()}, dict(cfg.effects), source,
                float(ch.alpha_std), float(lab.plan.row(test).slowing_torque_Nm))


def _diagnose_model(path: Path, test: int) -> tuple[dict[str, float], dict[str, Any]]:
    try:
        rep = json.loads(path.read_text())
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=path, key="twin.diagnose_report") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not JSON: {e}", path=path, key="twin.diagnose_report") from None
    fm = rep.get("final_model") if isinstance(rep, dict) else None
    if not isinstance(fm, dict) or not isinstance(fm.get("base"), dict):
        raise InputError("no 'final_model' = {base, effects} in the report", path=path, key="final_model")
    if rep.get("reference_test", test) != test:
        raise InputError(f"the report is for test {rep.get('reference_test')}, the spec's twin is test {test}", path=path, key="reference_test")
    base = {k: float(v) for k, v in fm["base"].items()}
    return base, dict(fm.get("effects") or {})


def stored_reference(study: optuna.Study, lab: Lab, test: int) -> tuple[Config, dict[str, float]] | None:
    """The reference config and the fitted base parameters of a stored fit study, without
    aligning the campaign again: from the study's best trial and the reference test's
    engagement angle and measured drive settings that ``run_fit`` stored with it
    (``TWIN_REFERENCE``). None (align as ``run_fit`` does) unless that record is for this
    test and was derived from this lab folder's bytes by this version of the alignment
    and the loaders (:func:`~capper_tune.io.fingerprint.reference_digests`), and the best
    trial has exactly the recorded parameters. What it gives is what ``run_fit`` would:
    the same config, bit for bit."""
    rec = study.user_attrs.get(TWIN_REFERENCE)
    if not isinstance(rec, dict) or study.user_attrs.get("reference_test") != test:
        return None
    params, settings, eng = rec.get("params"), rec.get("measured_settings"), rec.get("engagement_angle_deg")
    if not (isinstance(params, list) and isinstance(settings, dict) and isinstance(eng, float)):
        return None
    if {k: rec.get(k) for k in ("lab", "code")} != reference_digests(lab.root):
        return None
    best = study.best_trial
    if set(best.params) != set(params):
        return None
    try:
        model = dataclasses.replace(ModelSettings(), **settings)
    except TypeError:  # a setting this version does not have
        return None
    cfg = config_for_test(lab, test, model=model).replace(engagement_angle_deg=eng)
    return cfg, {k: float(best.params[k]) for k in params}


def fitted_twin(lab: Lab, test: int, *, storage: str | optuna.storages.BaseStorage | None = None,
                diagnose_report: str | Path | None = None,
                spec_dir: Path | None = None, progress: bool = True, log: Callable[[str], None] = print) -> Twin:
    """The fitted twin: the stored ``fit-test-N`` study (run with the default budget if it is
    absent; a stored one is reused as it is, with no new trials) plus the accepted effects
    of a diagnose report.

    ``diagnose_report``: None looks for ``out/diagnose-test-N/report.json`` (relative to the
    working directory) and uses it if present; ``""`` means the base fit only; any other
    path (relative to ``spec_dir``) must exist. ``storage``: a ``--storage`` value or an
    open storage (:func:`capper_tune.studies.open_storage`); the study is opened once on it
    and its trials are read once. A stored study whose reference is current
    (:func:`stored_reference`) gives the twin without aligning the campaign; any other
    goes through ``run_fit`` (which stores that reference for the next lookup).
    """
    name = f"fit-test-{test}"
    st = open_storage(storage)  # one connection and one trial cache for the lookup and run_fit
    n_done = 0
    stored = None
    if name in optuna.get_all_study_names(st):
        study = optuna.load_study(study_name=name, storage=st)
        n_done = len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))
        stored = stored_reference(study, lab, test) if n_done else None
    if stored is not None:
        reference, base = stored
        source = f"study {name} ({n_done} trials)"
    else:  # no study, or none whose reference is current: align (and fit) as run_fit does
        from capper_tune.identify.fit import DEFAULT_TRIALS, run_fit

        if n_done == 0:
            log(f"no stored fit study '{name}': running it ({DEFAULT_TRIALS} trials)")
        fr = run_fit(lab, test, trials=n_done or DEFAULT_TRIALS, storage=st, progress=progress)
        reference, base = fr.reference.config, dict(fr.fitted)
        source = f"study {name} ({n_done or DEFAULT_TRIALS} trials)"
    effects: dict[str, Any] = {}
    report: Path | None
    if diagnose_report is None:
        cand = Path(f"out/diagnose-test-{test}/report.json")
        report = cand if cand.is_file() else None
        if report is None:
            source += f"; base fit only (no diagnose report at {cand})"
    elif diagnose_report == "":
        report = None
        source += "; base fit only (diagnose report disabled in the spec)"
    else:
        report = Path(diagnose_report)
        if not report.is_absolute() and spec_dir is not None:
            report = spec_dir / report
        if not report.is_file():
            raise InputError("no such diagnose report", path=report, key="twin.diagnose_report")
    if report is not None:
        b, effects = _diagnose_model(report, test)
        base.update(b)
        names = ", ".join(effects) or "none accepted"
        source += f" + diagnose report {report} (effects: {names})"
    return make_twin(lab, test, base, effects, reference=reference, source=source)


# --------------------------------------------------------------------------------------
# the campaign twin (sweep --twin REPORT.json)
# --------------------------------------------------------------------------------------


_SINGLE_TEST = "not a campaign report (no final_model.population); use the sweep spec's twin.diagnose_report for single-test reports"


def _number(v: Any, path: Path, key: str, *, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise InputError(f"expected a number, got {v!r}", path=path, key=key)
    x = float(v)
    if not math.isfinite(x):
        raise InputError(f"must be finite, got {v!r}", path=path, key=key)
    if positive and x <= 0.0:
        raise InputError(f"must be > 0, got {v!r}", path=path, key=key)
    return x


def _table(d: Mapping[str, Any], name: str, path: Path, key: str, *, required: bool = True) -> dict[str, Any] | None:
    v = d.get(name)
    if v is None and not required:
        return None
    if v is None:
        raise InputError("missing", path=path, key=key)
    if not isinstance(v, dict):
        raise InputError(f"expected an object, got {type(v).__name__}", path=path, key=key)
    return v


def read_campaign_report(path: str | Path) -> dict[str, Any]:
    """The twin's part of a campaign report, checked: ``base``, ``effects``,
    ``population``, ``measured_settings``, ``tests_fitted``, ``uncertainty`` and the number
    of ``samples``. Bad input raises InputError naming the file and the key; the file is
    only read."""
    p = Path(path)
    try:
        rep = json.loads(p.read_bytes().decode("utf-8"))
    except OSError as e:
        raise InputError(f"cannot read: {e.strerror}", path=p, key="--twin") from None
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", path=p, key="--twin") from None
    except json.JSONDecodeError as e:
        raise InputError(f"not JSON: {e}", path=p, key="--twin") from None
    if not isinstance(rep, dict):
        raise InputError(f"expected a JSON object (a campaign report), got {type(rep).__name__}", path=p, key="--twin")
    fm = _table(rep, "final_model", p, "final_model")
    assert fm is not None
    pop = fm.get("population")
    if pop is None:
        raise InputError(_SINGLE_TEST, path=p, key="final_model.population")
    pop = _table(fm, "population", p, "final_model.population")
    base = _table(fm, "base", p, "final_model.base")
    assert pop is not None and base is not None
    out_pop = {"alpha_mean": _number(pop.get("alpha_mean"), p, "final_model.population.alpha_mean", positive=True),
               "alpha_sd": _number(pop.get("alpha_sd"), p, "final_model.population.alpha_sd")}
    if out_pop["alpha_sd"] < 0.0:
        raise InputError(f"must be >= 0, got {pop['alpha_sd']!r}", path=p, key="final_model.population.alpha_sd")
    out_base: dict[str, float] = {}
    for k in ("slowing_torque_Nm", "engagement_offset_deg"):
        if k not in base:
            raise InputError("missing", path=p, key=f"final_model.base.{k}")
    for k, v in base.items():
        if k == "alpha":
            raise InputError("a campaign's alpha is final_model.population.alpha_mean, not a base parameter", path=p, key="final_model.base.alpha")
        out_base[k] = _number(v, p, f"final_model.base.{k}", positive=k == "slowing_torque_Nm")
    effects = _table(fm, "effects", p, "final_model.effects", required=False) or {}
    settings = _table(rep, "measured_settings", p, "measured_settings")
    assert settings is not None
    out_settings = {k: _number(v, p, f"measured_settings.{k}") for k, v in settings.items()}
    tests = rep.get("tests_fitted")
    if not isinstance(tests, list) or not tests or any(isinstance(t, bool) or not isinstance(t, int) for t in tests):
        raise InputError(f"expected a non-empty list of test numbers, got {tests!r}", path=p, key="tests_fitted")
    unc = _table(rep, "uncertainty", p, "uncertainty", required=False) or {}
    for k, u in unc.items():
        if not isinstance(u, dict):
            raise InputError(f"expected an object {{value, lo95, hi95, identifiable}}, got {u!r}", path=p, key=f"uncertainty.{k}")
    samples = _table(fm, "samples", p, "final_model.samples", required=False) or {}
    for k, smp in samples.items():
        if not isinstance(smp, dict) or "alpha" not in smp:
            raise InputError("expected an object {alpha, ...}", path=p, key=f"final_model.samples.{k}")
        _number(smp["alpha"], p, f"final_model.samples.{k}.alpha")
    kind = rep.get("kind")
    return {"base": out_base, "effects": effects, "population": out_pop, "measured_settings": out_settings,
            "tests_fitted": [int(t) for t in tests], "uncertainty": unc, "samples": len(samples),
            "kind": kind if isinstance(kind, str) else None}


def campaign_twin(lab: Lab, test: int, report: str | Path, *, log: Callable[[str], None] = print) -> Twin:
    """The twin of a campaign report (``fit --tests`` / ``diagnose --tests``): the nominal
    config of reference test ``test`` with the report's measured settings, its shared base
    (slowing torque, engagement offset), its effects and alpha = alpha_mean. No fit study
    is looked up or run.

    The fitted slowing torque is the model's threshold shared by every test of the
    campaign, so the twin's slowing scale is fitted / the reference test's set value (as
    :attr:`Twin.slowing_scale` reads it). The Monte Carlo draws take alpha from the fitted
    population (:meth:`Twin.draw_alpha`), not from the tester spread.
    """
    p = Path(report)
    m = read_campaign_report(p)
    if test not in lab.plan.tests:
        raise InputError(f"test {test} is not in the lab's test plan (tests {min(lab.plan.tests)}-{max(lab.plan.tests)})", key="twin.test")
    missing = [t for t in m["tests_fitted"] if t not in lab.plan.tests]
    if missing:
        log(f"note: {p} fitted tests {missing} that this lab ({lab.root}) does not have: is it the campaign of another machine?")
    if test not in m["tests_fitted"]:
        log(f"note: reference test {test} is not among the campaign's fitted tests; its recipe is the twin's reference, "
            "the machine parameters are the campaign's")
    cfg = config_for_test(lab, test)
    try:
        cfg = cfg.replace(**m["measured_settings"])
    except InputError as e:
        raise InputError(e.message, path=p, key=f"measured_settings.{e.key}" if e.key else "measured_settings") from None
    try:
        cfg = cfg.replace(effects=m["effects"])
    except InputError as e:
        raise InputError(e.message, path=p, key=f"final_model.{e.key}" if e.key else "final_model.effects") from None
    base = {**m["base"], "alpha": m["population"]["alpha_mean"]}
    try:
        cfg = cfg.replace(**base)
    except InputError as e:
        raise InputError(e.message, path=p, key=f"final_model.base.{e.key}" if e.key else "final_model.base") from None
    names = ", ".join(cfg.effects) or "none"
    tf = m["tests_fitted"]
    kind = f"{m['kind']}, " if m["kind"] else ""
    source = (f"campaign report {p} ({kind}tests {_ranges(tf)}; effects: {names}; alpha from the population "
              f"N({m['population']['alpha_mean']:.4g}, {m['population']['alpha_sd']:.4g}))")
    pop = m["population"]
    campaign = {"report": str(p), "kind": m["kind"], "tests_fitted": tf, "measured_settings": m["measured_settings"],
                "uncertainty": m["uncertainty"], "samples": m["samples"]}
    return Twin(cfg, test, base, dict(cfg.effects), source, pop["alpha_sd"] / pop["alpha_mean"],
                float(lab.plan.row(test).slowing_torque_Nm), population=dict(pop), campaign=campaign)


def _ranges(tests: list[int]) -> str:
    """1,2,3,5 -> '1-3,5'."""
    out: list[str] = []
    ts = sorted(set(tests))
    i = 0
    while i < len(ts):
        j = i
        while j + 1 < len(ts) and ts[j + 1] == ts[j] + 1:
            j += 1
        out.append(str(ts[i]) if i == j else f"{ts[i]}-{ts[j]}")
        i = j + 1
    return ",".join(out)
