"""The lab file formats as a synthetic campaign writes them (tester exports, test
plan, drive traces) and the resampling of a fine simulation to a 1 kHz drive log.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from capper_tune.errors import InputError

__all__ = ["FINE_DT_S", "TRACE_HEADER"]

# --------------------------------------------------------------------------------------
# writers
# --------------------------------------------------------------------------------------


_RPM = 60.0 / (2.0 * math.pi)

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

TESTER_STOP_NM = 2.6

#: tester: speed, axial load, angle step, stop level, noise
TESTER_STEP_DEG = 0.5

TESTER_NOISE_NM = 0.004

#: trace sample period [s]
SAMPLE_PERIOD_S = 1.0e-3

#: output step of the simulation before resampling to 1 kHz [s]
FINE_DT_S = 5.0e-5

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
