"""The twin a sweep runs on: the reference test's config with the stored fit and the
accepted effects of a diagnose report (:func:`fitted_twin`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna

from capper_tune.errors import InputError
from capper_tune.io.campaign import Lab
from capper_tune.studies import make_storage
from capper_tune.twin.config import Config, characteristic_for_lab, config_for_test

__all__ = ["Twin", "fitted_twin"]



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
    alpha_std_rel : the tester's alpha spread relative to its mean [-]
    set_slowing_torque_Nm : the reference test's slowing torque as set on the machine [Nm]
    """

    config: Config
    test: int
    base: dict[str, float]
    effects: dict[str, Any]
    source: str
    alpha_std_rel: float
    set_slowing_torque_Nm: float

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

    def describe(self) -> dict[str, Any]:
        return {"test": self.test, "source": self.source, "base": self.base, "effects": self.effects,
                "alpha": self.alpha, "alpha_std_rel": self.alpha_std_rel,
                "slowing_torque_set_Nm": self.set_slowing_torque_Nm,
                "slowing_torque_model_Nm": self.config.recipe.slowing_torque_Nm}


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


def fitted_twin(lab: Lab, test: int, *, storage: str | None = None, diagnose_report: str | Path | None = None,
                spec_dir: Path | None = None, progress: bool = True, log: Callable[[str], None] = print) -> Twin:
    """The fitted twin: the stored ``fit-test-N`` study (run with the default budget if it is
    absent; a stored one is reused as it is, with no new trials) plus the accepted effects
    of a diagnose report.

    ``diagnose_report``: None looks for ``out/diagnose-test-N/report.json`` (relative to the
    working directory) and uses it if present; ``""`` means the base fit only; any other
    path (relative to ``spec_dir``) must exist.
    """
    from capper_tune.identify.fit import DEFAULT_TRIALS, run_fit

    name = f"fit-test-{test}"
    st = make_storage(storage)
    n_done = 0
    if name in optuna.get_all_study_names(st):
        tr = optuna.load_study(study_name=name, storage=st).get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        n_done = len(tr)
    if n_done == 0:
        log(f"no stored fit study '{name}': running it ({DEFAULT_TRIALS} trials)")
    fr = run_fit(lab, test, trials=n_done or DEFAULT_TRIALS, storage=storage, progress=progress)
    base = dict(fr.fitted)
    effects: dict[str, Any] = {}
    source = f"study {name} ({n_done or DEFAULT_TRIALS} trials)"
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
    return make_twin(lab, test, base, effects, reference=fr.reference.config, source=source)
