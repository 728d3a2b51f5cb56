"""Synthetic test campaigns in the lab formats, made by the project's own model.

:func:`generate_campaign` writes a complete lab folder (the formats of ``lab/README.md``)
whose drive traces are simulations of the project's Rust core, optionally with a planted
effect that the fitting model does not declare, and returns the ground truth (also written
to ``truth.json``, which the loaders ignore). With a known truth, the alignment, the fit and
``diagnose`` can be checked for bias.

How the campaign is made (every random number from one ``numpy.random.Generator(seed)``,
drawn in a fixed order, so a seed gives byte-identical files):

``machine.toml``, ``cam/cam_low.xlsx``, ``cam/cam_high.xlsx``
    Copied byte-for-byte from the template lab folder (default: the bundled one). The cam
    speed and gearing factor of each series are read from its sheet (B2/B3).
``tests.csv``
    ``n_low`` tests of the low series (closure 60 rpm), then ``n_high`` of the high series
    (closure 90 rpm); slowing torque as *set on the machine* = ``slowing_torque_Nm``;
    rotation start 45 deg of cam; the rotational current limit of the data sheet.
``torque_char/sample_A..E.txt``
    Five tester samples: the template lab's fitted characteristic f, scaled by the
    sample's own lot factor (lognormal, :data:`LOT_SPREAD`), shifted by a random onset in
    the first 90 deg, sampled every 0.5 deg until the torque passes 2.6 Nm, with
    :data:`TESTER_NOISE_NM` of noise, 3 decimals; latin-1 text (the header carries a
    degree sign), CRLF, ``;``-separated, decimal commas.
``runs/test_NN.csv``
    The folder is loaded back with :func:`capper_tune.lab.load_lab`, so that every run is
    simulated with *the campaign's own* characteristic f (the polynomial the fit will use,
    fitted to the synthetic tester curves) and :func:`capper_tune.config.config_for_test`.
    Per test: alpha = ``alpha_nominal`` x the sample's lot factor (so the truth's alpha is
    relative to that f), the true slowing torque, a random engagement angle
    (:data:`ENGAGEMENT_RANGE_DEG`), the model settings of :data:`TRUE_MODEL_SETTINGS`
    (reference rate limit 3000 rad/s^2 = 28648 rpm/s, speed-sensor disturbance 2.3 rpm at
    2 per revolution, as the real lab shows), the planted effect. The core is run on a
    fine output grid (:data:`FINE_DT_S`) and resampled at 1 kHz: instantaneous channels
    (positions, speeds, speed reference) at the sample instant, drive channels (torques,
    i_q references) as the mean over the preceding 1 ms, as a drive logs them. Then:

    - a random recording trigger: cam angle 0 falls :data:`TRIGGER_RANGE_S` after the
      first sample (a multiple of :data:`FINE_DT_S`, so no interpolation is needed); the
      samples before cam angle 0 hold the idle machine state (the model's state at t = 0);
      the trace lasts one cam cycle + 0.2 s, like the real exports;
    - the drive switch-off of the real machine, as a stall timer: once the head has been
      held for :data:`SWITCH_OFF_DELAY_S` the drive switches the spindle off. The model
      does it itself (``stall_release_s``), so whatever the head does until then (a top
      load that relaxes as the cam lifts can let it slip on) is simulated. The logged
      speed reference then ramps to 0 at the reference rate limit, and when it reaches 0
      the drive is disabled (rotational i_q reference and torque 0);
    - the angle counter is not reset between tests: a random offset
      (:data:`COUNTER_RANGE_DEG`) is added, and the counter is quantised to encoder counts;
    - measurement noise of the real lab's size (:data:`NOISE`, estimated on the real
      traces with a robust second-difference estimator) on the measured channels; the
      command channels (cam reference, speed references) are noise-free as in the real
      files, and every channel is rounded to the decimals of the real files.

    Notes on the disturbance. It is locked to the head angle since the cycle start, with
    one phase for the machine, as in the real lab (its phase against the counter angle
    varies from test to test, against the head angle it does not). The phase is 0 by
    default because the model's disturbance is additive and does not vanish at
    standstill: with sin(phase) != 0 the idle sensor reads a constant speed and the PI
    either winds the i_q reference up against the held head or lets the head creep
    before the rotation start; the real traces read 0 at rest. The model's stiff speed
    loop (K_ps x 100) rejects the sensor disturbance: the head's true speed (the counter)
    carries ~2.3 rpm of it and the measured speed channel only ~0.17 rpm, so an estimator
    that reads the amplitude off the measured speed channel does not find it.

    ``ref vertical speed [count/s]`` is the model's own position-loop output,
    ``vert_kpp (y_ref - y)`` [m/s], converted with the screw lead and the encoder
    resolution; ``ref rotational speed [count/s]`` with the encoder resolution.
``reopen.csv``
    Not a model output (the model has no reopening): the simulated closure torque times a
    relaxation factor (lognormal around :data:`REOPEN_RATIO`), 2 decimals.

Command line, for manual inspection::

    python -m capper_tune.synthetic OUT_DIR --effect top_load_friction \\
        --param stiffness_N_per_m=6e4 --param mu_r_m=2e-3 --seed 1
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from capper_tune.errors import InputError

__all__ = [
    "COUNTER_RANGE_DEG",
    "ENGAGEMENT_RANGE_DEG",
    "FINE_DT_S",
    "LOT_SPREAD",
    "NOISE",
    "SWITCH_OFF_DELAY_S",
    "TRACE_HEADER",
    "TRIGGER_RANGE_S",
    "TRUE_MODEL_SETTINGS",
    "generate_campaign",
    "main",
]

#: lognormal sd of the per-sample torque-load factor (tester and capping samples alike)
LOT_SPREAD = 0.03
#: engagement angle of the thread after contact, uniform [deg]
ENGAGEMENT_RANGE_DEG = (20.0, 90.0)
#: cam angle 0 falls this long after the first trace sample, uniform [s]
TRIGGER_RANGE_S = (0.05, 0.2)
#: angle-counter offset, uniform [deg]
COUNTER_RANGE_DEG = (0.0, 10000.0)
#: output step of the simulation before resampling to 1 kHz [s]
FINE_DT_S = 5.0e-5
#: trace sample period [s]
SAMPLE_PERIOD_S = 1.0e-3
#: the trace lasts one cam cycle plus this [s]
TRACE_EXTRA_S = 0.2
#: the drive switches off once the head has been held this long [s] (real lab: ~0.115 s)
SWITCH_OFF_DELAY_S = 0.115
#: model settings of the synthetic machine (the model's own knobs, measured on the real lab)
TRUE_MODEL_SETTINGS: dict[str, float] = {
    "rot_ref_ramp_rpm_per_s": 3000.0 * 60.0 / (2.0 * math.pi),
    "speed_dist_amp_rpm": 2.3,
    "speed_dist_per_rev": 2.0,
    "speed_dist_phase_rad": 0.0,
}
#: (cam sheet, closure speed [rpm]) per series
SERIES = {"low": ("cam_low.xlsx", 60.0), "high": ("cam_high.xlsx", 90.0)}
ROTATION_START_CAM_DEG = 45.0
#: tester: speed, axial load, angle step, stop level, noise
TESTER_STEP_DEG = 0.5
TESTER_STOP_NM = 2.6
TESTER_NOISE_NM = 0.004
TESTER_ONSET_RANGE_DEG = (10.0, 90.0)
TESTER_SAMPLES = ("A", "B", "C", "D", "E")
#: opening torque / closure torque, and its lognormal spread
REOPEN_RATIO = 0.8
REOPEN_SPREAD = 0.07

#: the trace header: (channel [unit], decimals, noise sigma in the file unit)
TRACE_HEADER: tuple[tuple[str, int, float], ...] = (
    ("time [s]", 3, 0.0),
    ("ref vertical position [mm]", 4, 0.0),
    ("ref vertical speed [count/s]", 0, 4.0),
    ("ref iq vertical [A]", 4, 5.0e-4),
    ("vertical position [mm]", 4, 1.1e-3),
    ("vertical speed [mm/s]", 3, 3.0e-3),
    ("vertical torque [Nm]", 4, 8.0e-3),
    ("ref rotational speed [count/s]", 0, 0.0),
    ("ref iq rotational [A]", 4, 1.0e-2),
    ("rotational torque [Nm]", 4, 1.0e-2),
    ("rotational speed [rpm]", 1, 1.1),
    ("rotational angle [deg]", 3, 0.0),
)
#: noise sigma per channel, in the file's unit (see TRACE_HEADER)
NOISE: dict[str, float] = {name: s for name, _, s in TRACE_HEADER}

_RPM = 60.0 / (2.0 * math.pi)
_TRUTH = "truth.json"


# --------------------------------------------------------------------------------------
# writers
# --------------------------------------------------------------------------------------


def _comma(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}".replace(".", ",")


def _tester_text(sample: str, neck_finish: str, angle_deg: np.ndarray, torque: np.ndarray) -> str:
    lines = [
        "TORQUE TESTER TT-200  s/n 41873",
        f"Sample: {sample}   Closure: {neck_finish} CSD   Speed: 6 rpm   Axial load: 10 N",
        "Operator: QA lab   Ambient: 23 \u00b0C",
        "Angle[deg];Torque[Nm]",
    ]
    lines += [f"{_comma(a, 1)};{_comma(t, 3)}" for a, t in zip(angle_deg, torque, strict=True)]
    return "\r\n".join(lines) + "\r\n"


def _tester_curve(
    ch: Any, scale: float, onset_deg: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A tester run: scale x f(angle - onset) + noise, stopped once it passes 2.6 Nm."""
    # f grows past theta_max along its tangent, so the stop level is always reached
    top = math.degrees(ch.theta_max_rad) + onset_deg + 720.0
    angle = np.arange(0.0, top + TESTER_STEP_DEG, TESTER_STEP_DEG)
    clean = scale * ch.evaluate(np.radians(angle - onset_deg))
    noisy = np.round(clean + rng.normal(0.0, TESTER_NOISE_NM, len(angle)), 3)
    above = np.nonzero(noisy > TESTER_STOP_NM)[0]
    if len(above) == 0:
        raise InputError("synthetic tester curve never reaches the stop torque", key="template")
    n = int(above[0]) + 1
    return angle[:n], noisy[:n]


def _plan_text(rows: Sequence[Mapping[str, Any]]) -> str:
    cols = (
        "test", "series", "sample", "cam_sheet", "cam_speed_deg_s", "gearing_factor",
        "closure_speed_rpm", "slowing_torque_Nm", "rotation_start_cam_deg", "current_limit_rot_A",
    )  # fmt: skip
    out = [",".join(cols)]
    for r in rows:
        out.append(",".join(f"{r[c]:g}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    return "\n".join(out) + "\n"


def _format_trace(test: int, cols: Sequence[np.ndarray]) -> str:
    head = [
        "# single-head capper prototype - drive trace export",
        f"# test: {test}",
        f"# sample_period_s: {SAMPLE_PERIOD_S:g}",
        ",".join(name for name, _, _ in TRACE_HEADER),
    ]
    fmts = [f"{{:.{d}f}}" if d else "{:d}" for _, d, _ in TRACE_HEADER]
    conv: list[list[Any]] = []
    for (_, d, _), c in zip(TRACE_HEADER, cols, strict=True):
        conv.append(np.rint(c).astype(np.int64).tolist() if d == 0 else c.tolist())
    fmt_row = ",".join(fmts)
    body = [fmt_row.format(*vals) for vals in zip(*conv, strict=True)]
    return "\n".join(head + body) + "\n"


# --------------------------------------------------------------------------------------
# the drive trace of one test
# --------------------------------------------------------------------------------------


def _trace_columns(
    res: Any,
    cfg: Any,
    machine: Any,
    *,
    m_trigger: int,
    n_samples: int,
    counter_offset_rad: float,
    rng: np.random.Generator,
) -> tuple[list[np.ndarray], dict[str, float]]:
    """The 12 trace channels (file units, rounded) of one simulated test, and event truth."""
    from capper_tune._core import OUTPUT_NAMES

    d = np.array(res.data, dtype=np.float64)  # fine grid, t = i * FINE_DT_S
    col = {n: i for i, n in enumerate(OUTPUT_NAMES)}
    ratio = round(SAMPLE_PERIOD_S / FINE_DT_S)
    t_fine = d[:, col["time_s"]]
    if abs(t_fine[1] - FINE_DT_S) > 1e-9:
        raise InputError("the simulation did not run on the fine output grid", key="out_dt_s")
    summ = res.summary
    ramp = cfg.model.rot_ref_ramp_rpm_per_s / _RPM
    # the drive's switch-off (the model's stall release): its speed reference steps to 0
    t_stop = float(summ["t_stop_s"])
    ref = d[:, col["rot_speed_ref_rad_s"]]
    t_slow = float(summ["t_slowing_s"])
    off = (t_fine > t_slow) & (ref == 0.0) if math.isfinite(t_slow) else np.zeros(len(t_fine), bool)
    t_off = float(t_fine[np.argmax(off)]) if off.any() else math.inf
    if math.isfinite(t_off):
        after = t_fine >= t_off
        level = float(np.interp(t_off, t_fine, ref))
        if ramp > 0:
            ref[after] = np.maximum(level - ramp * (t_fine[after] - t_off), 0.0)
            t_zero = t_off + level / ramp
        else:
            ref[after] = 0.0
            t_zero = t_off
        dead = t_fine > t_zero
        for name in ("iq_ref_rot_A", "rot_torque_Nm"):
            d[dead, col[name]] = 0.0
    else:
        t_zero = math.inf
    # pad: m_trigger + ratio rows of the idle state (row 0) in front
    q0 = m_trigger + ratio
    need = ratio * n_samples + ratio + 1
    pad = np.repeat(d[:1], q0, axis=0)
    full = np.vstack([pad, d])
    if len(full) < need:
        raise InputError("the simulation is shorter than the trace", key="t_end_s")
    full = full[:need]
    inst = full[ratio : ratio * n_samples + ratio : ratio]  # sample instants
    mean = full[1 : ratio * n_samples + 1].reshape(n_samples, ratio, -1).mean(axis=1)
    tau = np.arange(n_samples) * SAMPLE_PERIOD_S - m_trigger * FINE_DT_S
    idle = tau < 0
    inst[idle] = d[0]
    mean[idle] = d[0]

    counts = float(machine.drive.encoder_counts_per_rev)
    lead = machine.vertical.mechanics.screw_lead_mm * 1e-3
    kpp = cfg.model.vert_kpp
    y, y_ref = inst[:, col["height_m"]], inst[:, col["height_ref_m"]]
    i_lim = cfg.recipe.current_limit_rot_A
    iq_rot = mean[:, col["iq_ref_rot_A"]]
    angle = inst[:, col["head_angle_rad"]] + counter_offset_rad
    angle_q = np.rint(angle / (2.0 * math.pi) * counts) * (360.0 / counts)
    clean = [
        np.arange(n_samples) * SAMPLE_PERIOD_S,
        y_ref * 1e3,
        kpp * (y_ref - y) / lead * counts,
        mean[:, col["iq_ref_vert_A"]],
        y * 1e3,
        inst[:, col["vert_speed_m_s"]] * 1e3,
        mean[:, col["vert_torque_Nm"]],
        inst[:, col["rot_speed_ref_rad_s"]] / (2.0 * math.pi) * counts,
        iq_rot,
        mean[:, col["rot_torque_Nm"]],
        inst[:, col["head_speed_meas_rad_s"]] * _RPM,
        angle_q,
    ]
    cols = []
    for (name, dec, sigma), c in zip(TRACE_HEADER, clean, strict=True):
        noise = rng.normal(0.0, 1.0, n_samples) * sigma if sigma > 0 else np.zeros(n_samples)
        if name.startswith("ref iq rotational"):
            noise[np.abs(c) >= 0.999 * i_lim] = 0.0  # a saturated reference is exact
        cols.append(np.round(c + noise, dec))
    t0 = m_trigger * FINE_DT_S
    th_contact = float(np.interp(summ["t_contact_s"], t_fine, d[:, col["head_angle_rad"]]))
    events = {
        "t_cam0_s": t0,
        "t_contact_s": t0 + float(summ["t_contact_s"]),
        "t_slowing_s": t0 + float(summ["t_slowing_s"]),
        "t_stop_s": t0 + t_stop,
        "t_switch_off_s": t0 + t_off,
        "t_drive_disabled_s": t0 + t_zero,
        "angle_offset_deg": math.degrees(counter_offset_rad + th_contact),
    }
    return cols, events


# --------------------------------------------------------------------------------------
# the campaign
# --------------------------------------------------------------------------------------


def _check_out_dir(out: Path, template: Path) -> None:
    ro, rt = out.resolve(), template.resolve()
    if ro == rt or rt in ro.parents or ro in rt.parents:
        raise InputError("refusing to write into (or around) the template lab folder", path=out)
    if out.exists():
        if not out.is_dir():
            raise InputError("exists and is not a directory", path=out)
        if any(out.iterdir()) and not (out / _TRUTH).is_file():
            raise InputError(
                f"not empty and not a synthetic campaign (no {_TRUTH}); refusing to overwrite",
                path=out,
            )


def _effect_config(
    effect: str | None, effect_params: Mapping[str, float] | None
) -> tuple[str | None, dict[str, float]]:
    from capper_tune.effects import EFFECTS, validate_effects

    params = {k: float(v) for k, v in (effect_params or {}).items()}
    if effect is None:
        if params:
            raise InputError("effect parameters given without an effect", key="effect_params")
        return None, {}
    if effect not in EFFECTS:
        raise InputError(f"unknown effect; known: {', '.join(EFFECTS)}", key="effect")
    validate_effects({effect: params})
    return effect, params


def generate_campaign(
    out_dir: str | Path,
    *,
    effect: str | None = None,
    effect_params: Mapping[str, float] | None = None,
    also: Mapping[str, Mapping[str, float]] | None = None,
    alpha_nominal: float = 1.15,
    slowing_torque_Nm: float = 0.6,
    true_slowing_torque_Nm: float | None = None,
    seed: int = 0,
    n_low: int = 10,
    n_high: int = 10,
    fidelity: str = "averaged",
    template: str | Path | None = None,
    model_overrides: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Write a synthetic lab campaign to ``out_dir`` and return its ground truth.

    Parameters
    ----------
    out_dir
        Target folder (created; an existing one must be empty or a previous synthetic
        campaign, i.e. hold a ``truth.json``).
    effect, effect_params
        An effect of :data:`capper_tune.effects.EFFECTS` planted in every run, with its
        parameters (names as in the effect's spec), or None for the null case.
    also
        Further effects planted in every run, ``{name: {param: value}}`` (a campaign
        with more than one missing effect).
    alpha_nominal
        The lot's torque-load rate on the machine; each capping sample gets
        ``alpha_nominal`` x its own lot factor.
    slowing_torque_Nm
        The slowing torque as set on the machine (written to ``tests.csv``).
    true_slowing_torque_Nm
        The slowing torque the simulated machine actually applies (default: the set value).
    seed
        Seed of the ``numpy.random.Generator``; the same seed gives identical files.
    n_low, n_high
        Number of tests of each series (tests are numbered low first).
    fidelity
        ``"averaged"`` or ``"switching"``.
    template
        Lab folder to copy the data sheet and cam sheets from and to take f from
        (default: the bundled lab).
    model_overrides
        Extra true model settings (:class:`capper_tune.config.ModelSettings` fields)
        merged over :data:`TRUE_MODEL_SETTINGS`, e.g. ``{"speed_dist_phase_rad": 2.2}``.

    Returns
    -------
    dict
        The ground truth (as in ``truth.json``): ``seed``, ``effect``, ``effect_params``,
        ``alpha_nominal``, ``slowing_torque_set_Nm``, ``slowing_torque_true_Nm``,
        ``model_settings``, ``fidelity``, ``lot_spread``, ``tester`` (per sample: lot factor,
        onset), ``characteristic`` (the f the runs were simulated with), ``noise`` and
        ``tests``: per test (keys are test numbers as strings) ``series``, ``sample``,
        ``alpha``, ``lot_factor``, ``engagement_angle_deg``, ``t_cam0_s`` (trace time of cam
        angle 0), ``counter_offset_deg`` (counter minus head angle),
        ``angle_offset_deg`` (counter at contact), ``t_contact_s``, ``t_slowing_s``,
        ``t_stop_s`` (trace time), ``final_wrap_angle_deg``, ``closure_time_ms``,
        ``closure_torque_Nm`` (noiseless simulation), ``t_switch_off_s``,
        ``t_drive_disabled_s``.
    """
    from capper_tune.config import FIDELITIES, ModelSettings, characteristic_for_lab
    from capper_tune.config import config_for_test as _config_for_test
    from capper_tune.lab import bundled_lab_path, load_cam, load_lab
    from capper_tune.sim import simulate_batch

    if fidelity not in FIDELITIES:
        raise InputError(f"must be one of {FIDELITIES}, got {fidelity!r}", key="fidelity")
    if n_low < 0 or n_high < 0 or n_low + n_high < 1:
        raise InputError("need at least one test (n_low, n_high >= 0)", key="n_low")
    if n_low + n_high > 99:
        raise InputError("at most 99 tests (runs/test_NN.csv)", key="n_high")
    if not (alpha_nominal > 0 and math.isfinite(alpha_nominal)):
        raise InputError("must be a positive number", key="alpha_nominal")
    t_slow_true = slowing_torque_Nm if true_slowing_torque_Nm is None else true_slowing_torque_Nm
    for key, v in (
        ("slowing_torque_Nm", slowing_torque_Nm),
        ("true_slowing_torque_Nm", t_slow_true),
    ):
        if not (v > 0 and math.isfinite(v)):
            raise InputError("must be a positive number", key=key)
    eff_name, eff_params = _effect_config(effect, effect_params)
    also_cfg = dict(_effect_config(n, p) for n, p in (also or {}).items())
    if eff_name is not None and eff_name in also_cfg:
        raise InputError("the same effect given twice", key=f"also.{eff_name}")
    known = {f.name for f in dataclasses.fields(ModelSettings)} - {
        "fidelity",
        "out_dt_s",
        "t_end_s",
    }
    for k in model_overrides or {}:
        if k not in known:
            raise InputError("unknown model setting", key=f"model_overrides.{k}")
    settings = {**TRUE_MODEL_SETTINGS, **dict(model_overrides or {})}
    model = ModelSettings(**{**settings, "fidelity": fidelity, "out_dt_s": FINE_DT_S})
    step = model.dt_switching_s if fidelity == "switching" else model.dt_averaged_s
    if abs(FINE_DT_S / step - round(FINE_DT_S / step)) > 1e-9:
        raise InputError(f"the solver step must divide {FINE_DT_S:g} s", key="dt")

    tpl = Path(template) if template is not None else bundled_lab_path()
    out = Path(out_dir)
    _check_out_dir(out, tpl)
    tlab = load_lab(tpl)
    ch0 = characteristic_for_lab(tlab)
    machine = tlab.machine
    rng = np.random.default_rng(seed)

    # --- copied files (truth.json first marks the folder as a synthetic campaign) ---
    for sub in ("cam", "runs", "torque_char"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    (out / _TRUTH).write_text(json.dumps({"generator": "capper_tune.synthetic", "complete": False}))
    for old in (out / "runs").glob("test_*.csv"):
        old.unlink()
    shutil.copyfile(tpl / "machine.toml", out / "machine.toml")
    sheets = {}
    for series, (sheet, _) in SERIES.items():
        src = tpl / "cam" / sheet
        if not src.is_file():
            raise InputError(f"template has no cam sheet {sheet}", path=src)
        shutil.copyfile(src, out / "cam" / sheet)
        sheets[series] = load_cam(out / "cam" / sheet)

    # --- random draws, in a fixed order ---
    n_tests = n_low + n_high
    tester_scale = np.exp(rng.normal(0.0, LOT_SPREAD, len(TESTER_SAMPLES)))
    tester_onset = rng.uniform(*TESTER_ONSET_RANGE_DEG, len(TESTER_SAMPLES))
    lot = np.exp(rng.normal(0.0, LOT_SPREAD, n_tests))
    eng = rng.uniform(*ENGAGEMENT_RANGE_DEG, n_tests)
    trig_lo, trig_hi = (round(x / FINE_DT_S) for x in TRIGGER_RANGE_S)
    m_trig = rng.integers(trig_lo, trig_hi + 1, n_tests)
    counter = rng.uniform(*COUNTER_RANGE_DEG, n_tests)
    reopen_f = np.exp(rng.normal(0.0, REOPEN_SPREAD, n_tests))

    # --- tester exports ---
    for s, a, o in zip(TESTER_SAMPLES, tester_scale, tester_onset, strict=True):
        ang, tq = _tester_curve(ch0, float(a), float(o), rng)
        text = _tester_text(s, machine.container.neck_finish, ang, tq)
        (out / "torque_char" / f"sample_{s}.txt").write_bytes(text.encode("latin-1"))
    for old in (out / "torque_char").glob("*.txt"):
        if old.stem.removeprefix("sample_") not in TESTER_SAMPLES:
            old.unlink()

    # --- test plan ---
    rows = []
    for i in range(n_tests):
        series = "low" if i < n_low else "high"
        cam = sheets[series]
        rows.append({
            "test": i + 1,
            "series": series,
            "sample": f"P{i + 1:02d}",
            "cam_sheet": SERIES[series][0],
            "cam_speed_deg_s": math.degrees(cam.cam_speed_rad_s),
            "gearing_factor": float(cam.gearing_factor),
            "closure_speed_rpm": SERIES[series][1],
            "slowing_torque_Nm": float(slowing_torque_Nm),
            "rotation_start_cam_deg": ROTATION_START_CAM_DEG,
            "current_limit_rot_A": float(machine.rotational.mechanics.current_limit_A),
        })  # fmt: skip
    (out / "tests.csv").write_text(_plan_text(rows), encoding="utf-8", newline="")
    (out / "reopen.csv").unlink(missing_ok=True)

    # --- the runs, simulated with the campaign's own characteristic ---
    lab = load_lab(out)
    ch = characteristic_for_lab(lab)
    cfgs = []
    n_samples = []
    for i, r in enumerate(rows):
        cfg = _config_for_test(lab, r["test"], model=model)
        n = round((cfg.recipe.cycle_s + TRACE_EXTRA_S) / SAMPLE_PERIOD_S)
        n_samples.append(n)
        cfg = cfg.replace(
            alpha=float(alpha_nominal * lot[i]),
            engagement_angle_deg=float(eng[i]),
            slowing_torque_Nm=float(t_slow_true),
            stall_release_s=SWITCH_OFF_DELAY_S,
            t_end_s=n * SAMPLE_PERIOD_S + 2 * FINE_DT_S,
        )
        if eff_name is not None:
            cfg = cfg.with_effect(eff_name, **eff_params)
        for name, params in also_cfg.items():
            cfg = cfg.with_effect(name, **params)
        cfgs.append(cfg)
    tests: dict[str, dict[str, Any]] = {}
    reopen_lines = ["sample,opening_torque_Nm"]
    for k0 in range(0, n_tests, 4):  # small batches keep the fine outputs' memory low
        results = simulate_batch(cfgs[k0 : k0 + 4], fidelity)
        for k, res in enumerate(results, start=k0):
            r, cfg = rows[k], cfgs[k]
            summ = res.summary  # type: ignore[union-attr]
            if not summ["stalled"]:
                raise InputError(
                    f"test {r['test']}: the simulated head never stops (effect too strong?)",
                    key="effect_params",
                )
            cols, ev = _trace_columns(
                res,
                cfg,
                machine,
                m_trigger=int(m_trig[k]),
                n_samples=n_samples[k],
                counter_offset_rad=math.radians(float(counter[k])),
                rng=rng,
            )
            (out / "runs" / f"test_{r['test']:02d}.csv").write_text(
                _format_trace(r["test"], cols), encoding="utf-8", newline=""
            )
            tests[str(r["test"])] = {
                "series": r["series"],
                "sample": r["sample"],
                "alpha": float(alpha_nominal * lot[k]),
                "lot_factor": float(lot[k]),
                "engagement_angle_deg": float(eng[k]),
                "counter_offset_deg": float(counter[k]),
                **ev,
                "final_wrap_angle_deg": float(summ["final_wrap_angle_deg"]),
                "closure_time_ms": float(summ["closure_time_ms"]),
                "closure_torque_Nm": float(summ["closure_torque_Nm"]),
            }
            opening = float(summ["closure_torque_Nm"]) * REOPEN_RATIO * float(reopen_f[k])
            reopen_lines.append(f"{r['sample']},{opening:.2f}")
    (out / "reopen.csv").write_text("\n".join(reopen_lines) + "\n", encoding="utf-8", newline="")

    truth: dict[str, Any] = {
        "generator": "capper_tune.synthetic",
        "complete": True,
        "seed": int(seed),
        "template": str(tpl.resolve()),
        "effect": eff_name,
        "effect_params": eff_params,
        "also": also_cfg,
        "alpha_nominal": float(alpha_nominal),
        "alpha_note": "alpha relative to this campaign's own characteristic f "
        "(fitted to its tester files), the one config_for_test uses",
        "slowing_torque_set_Nm": float(slowing_torque_Nm),
        "slowing_torque_true_Nm": float(t_slow_true),
        "fidelity": fidelity,
        "model_settings": {k: float(v) for k, v in settings.items()},
        "lot_spread": LOT_SPREAD,
        "tester": {
            s: {"lot_factor": float(a), "onset_deg": float(o)}
            for s, a, o in zip(TESTER_SAMPLES, tester_scale, tester_onset, strict=True)
        },
        "characteristic": {
            "coeffs": list(ch.coeffs),
            "theta_max_rad": ch.theta_max_rad,
            "template_coeffs": list(ch0.coeffs),
            "template_theta_max_rad": ch0.theta_max_rad,
        },
        "noise": dict(NOISE),
        "drive_switch_off": {
            "held_for_s": SWITCH_OFF_DELAY_S,
            "note": "a stall timer: once the head has been held this long the drive switches "
            "the spindle off (the model's stall_release_s); the logged speed reference then "
            "ramps to 0 and the drive is disabled",
        },
        "tests": tests,
    }
    (out / _TRUTH).write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    (out / "README.md").write_text(_readme(truth), encoding="utf-8")
    return truth


def _readme(truth: Mapping[str, Any]) -> str:
    eff = truth["effect"] or "none (null case)"
    return (
        "# Synthetic capping test campaign\n\n"
        "Generated by `capper_tune.synthetic.generate_campaign` from the project's own model "
        f"(seed {truth['seed']}, fidelity `{truth['fidelity']}`), in the formats of the lab "
        "campaign. It is not measured data.\n\n"
        f"Planted effect: {eff}. The ground truth is in `truth.json` (outside the lab "
        "formats; the loaders ignore it).\n"
    )


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------


def _param(text: str) -> tuple[str, float]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        return k.strip(), float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {v!r}") from None


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m capper_tune.synthetic OUT_DIR [--effect NAME --param K=V ...]``."""
    ap = argparse.ArgumentParser(
        prog="python -m capper_tune.synthetic",
        description="Generate a synthetic capping campaign in the lab formats.",
    )
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--effect", default=None, help="effect to plant (capper_tune.effects)")
    ap.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--alpha-nominal", type=float, default=1.15)
    ap.add_argument("--slowing-torque", type=float, default=0.6, help="set on the machine [Nm]")
    ap.add_argument("--true-slowing-torque", type=float, default=None, help="applied [Nm]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-low", type=int, default=10)
    ap.add_argument("--n-high", type=int, default=10)
    ap.add_argument("--fidelity", choices=("averaged", "switching"), default="averaged")
    ap.add_argument("--template", type=Path, default=None, help="lab folder to start from")
    a = ap.parse_args(argv)
    try:
        truth = generate_campaign(
            a.out_dir,
            effect=a.effect,
            effect_params=dict(a.param),
            alpha_nominal=a.alpha_nominal,
            slowing_torque_Nm=a.slowing_torque,
            true_slowing_torque_Nm=a.true_slowing_torque,
            seed=a.seed,
            n_low=a.n_low,
            n_high=a.n_high,
            fidelity=a.fidelity,
            template=a.template,
        )
    except InputError as e:
        print(f"error: {e}")
        return 2
    print(f"wrote {len(truth['tests'])} tests to {a.out_dir} (truth: {a.out_dir / _TRUTH})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
