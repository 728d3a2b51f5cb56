"""Physics on the lab recipes: the two fidelities agree, and the switching model tracks.

Lab tests 6 (low series, 300 rpm) and 15 (high series, 500 rpm), nominal config
(alpha = 1). Outputs every 0.2 ms so that 2-degree wrap-angle bins are populated even at
full speed (500 rpm is 0.6 deg per 0.2 ms).

Tolerances (DESIGN.md, "Fidelities"): final wrap angle 2 deg, closure time 5 ms,
torque-against-wrap-angle RMS difference 0.03 Nm; speed 2% of 300 rpm; vertical 0.2 mm.
"""

from __future__ import annotations

import capper_tune as ct
import numpy as np
import pytest

OUT_DT = 2e-4
BIN_DEG = 2.0


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


@pytest.fixture(scope="module")
def runs(lab):
    out = {}
    for test in (6, 15):
        cfg = ct.config_for_test(lab, test).replace(out_dt_s=OUT_DT)
        out[test] = {fid: ct.simulate(cfg, fid) for fid in ("averaged", "switching")}
    return out


def _torque_by_wrap(r: ct.SimResult, edges: np.ndarray) -> np.ndarray:
    """Mean rot_torque_Nm per wrap-angle bin over the rotating part after contact and
    before the stop (NaN where a bin has no sample)."""
    df = r.frame
    s = r.summary
    sel = (df["time_s"] >= s["t_contact_s"]) & (df["time_s"] < s["t_stop_s"]) & (df["head_speed_rpm"] > 0)
    w = df.loc[sel, "wrap_angle_deg"].to_numpy()
    tq = df.loc[sel, "rot_torque_Nm"].to_numpy()
    idx = np.digitize(w, edges) - 1
    out = np.full(len(edges) - 1, np.nan)
    for b in range(len(edges) - 1):
        m = idx == b
        if m.any():
            out[b] = tq[m].mean()
    return out


@pytest.mark.parametrize("test", [6, 15])
def test_fidelities_agree(runs, test):
    av, sw = runs[test]["averaged"], runs[test]["switching"]
    sa, ss = av.summary, sw.summary
    assert sa["stalled"] and ss["stalled"]
    d_wrap = abs(sa["final_wrap_angle_deg"] - ss["final_wrap_angle_deg"])
    d_close = abs(sa["closure_time_ms"] - ss["closure_time_ms"])
    top = min(sa["final_wrap_angle_deg"], ss["final_wrap_angle_deg"])
    edges = np.arange(0.0, top + BIN_DEG, BIN_DEG)
    ta, ts = _torque_by_wrap(av, edges), _torque_by_wrap(sw, edges)
    both = ~np.isnan(ta) & ~np.isnan(ts)
    rms = float(np.sqrt(np.mean((ta[both] - ts[both]) ** 2)))
    print(
        f"test {test}: final wrap {sa['final_wrap_angle_deg']:.2f} / {ss['final_wrap_angle_deg']:.2f} deg "
        f"(d {d_wrap:.3f}), closure {sa['closure_time_ms']:.2f} / {ss['closure_time_ms']:.2f} ms "
        f"(d {d_close:.3f}), torque-angle RMS {rms:.4f} Nm over {both.sum()} bins"
    )
    assert d_wrap < 2.0
    assert d_close < 5.0
    assert both.sum() >= 0.9 * (len(edges) - 1), "the bins cover the capping range"
    assert rms <= 0.03
    # The comparison is not vacuous: the torque rises through the slowing torque.
    assert np.nanmax(ts) > 0.6


def test_switching_tracks_speed_and_cam(runs, lab):
    r = runs[6]["switching"]
    df = r.frame
    cfg = ct.config_for_test(lab, 6)
    t_rot = cfg.to_core("switching")["params"]["t_rot_start"]
    t_contact = r.summary["t_contact_s"]
    t = df["time_s"].to_numpy()
    sel = (t >= t_rot + 0.05) & (t < t_contact)
    assert sel.sum() > 100
    speed_err = np.abs(df["head_speed_rpm"].to_numpy()[sel] / 300.0 - 1.0).max()
    y_ref = df["head_height_ref_mm"].to_numpy()
    t_bottom = t[np.argmax(y_ref <= y_ref.min() + 1e-9)]
    cap = (t >= t_contact) & (t <= t_bottom)
    assert cap.sum() > 100
    y_err = np.abs(df["head_height_mm"].to_numpy()[cap] - y_ref[cap]).max()
    print(f"test 6 switching: speed error {100 * speed_err:.3f} %, vertical error {y_err:.4f} mm")
    assert speed_err < 0.02
    assert y_err < 0.2
    assert r.summary["max_vert_error_capping_mm"] < 0.2
