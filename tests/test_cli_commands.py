"""Every command run from the command line, its outputs checked for content.

``capper-tune simulate`` writes a trace (csv, parquet), a summary (strict JSON, NaN as
null) and a plot; each is compared with the same run made through the Python API (runs
are bit-identical, README "Python API"), and the plot is checked for the lines it drew and
for pixels. ``capper-tune diagnose`` runs on a small synthetic campaign with a planted
effect. The commands run as real processes (``python -m capper_tune.cli``) with this
checkout's ``PYTHONPATH``; the plot's line data is read in-process through a hook on
``capper_tune.plots.save_figure``.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import capper_tune as ct
import matplotlib.image as mpimg
import numpy as np
import pandas as pd
import pytest
from capper_tune import plots as plots_mod
from capper_tune.cli import main
from capper_tune.io.campaign import bundled_lab_path

SUMMARY_PRINTED = ("final_wrap_angle_deg", "closure_time_ms", "closure_torque_Nm", "t_contact_s", "t_slowing_s", "t_stop_s",
                   "cycle_time_s", "peak_rot_torque_Nm", "peak_vert_torque_Nm", "max_vert_error_capping_mm")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    src = str(Path(ct.__file__).resolve().parents[1])  # the checkout under test
    env["PYTHONPATH"] = os.pathsep.join([src, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    env["MPLBACKEND"] = "Agg"
    return env


def _cli(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "capper_tune.cli", *args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess[str], Path]]:
    """The three simulate commands, started at once (their start-up dominates; both cores)."""
    cmds: dict[str, list[str]] = {
        "csv": ["simulate", "--test", "6", "--out", "o/trace.csv", "--summary", "o/summary.json", "--plot", "o/plot.png"],
        "switching": ["simulate", "--test", "6", "--fidelity", "switching", "--out", "t.parquet", "--summary", "s.json"],
        "weak": ["simulate", "--config", "weak.toml", "--summary", "s.json"],
    }
    dirs = {k: tmp_path_factory.mktemp(k) for k in cmds}
    _config(dirs["weak"] / "weak.toml", "alpha = 0.05")
    procs = {k: subprocess.Popen([sys.executable, "-m", "capper_tune.cli", *a], cwd=dirs[k], env=_env(), stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for k, a in cmds.items()}
    out = {}
    for k, p in procs.items():
        so, se = p.communicate(timeout=600)
        out[k] = (subprocess.CompletedProcess(p.args, p.returncode, so, se), dirs[k])
    return out


def _strict_json(text: str) -> dict:
    def no_constant(c: str) -> None:
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=no_constant)


def _printed(stdout: str) -> dict[str, float]:
    out = {}
    for line in stdout.splitlines():
        m = re.match(r"^  (\w+)\s+(\S+)$", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


def test_python_m_cli_runs_the_cli(tmp_path):
    r = _cli("--help", cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout and "simulate" in r.stdout and "diagnose" in r.stdout


def test_simulate_writes_csv_summary_and_png(runs, lab):
    r, tmp_path = runs["csv"]
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    for what, p in (("trace", "o/trace.csv"), ("summary", "o/summary.json"), ("plot", "o/plot.png")):
        assert f"wrote {what}: {p}" in r.stdout.splitlines()
    want = ct.simulate(ct.config_for_test(lab, 6), fidelity="averaged")

    # the trace: every column of the run, the values round-tripped through text (pandas writes
    # the shortest repr that parses back to the same float64, so the comparison is exact)
    f = pd.read_csv(tmp_path / "o" / "trace.csv")
    assert list(f.columns) == list(want.frame.columns)
    pd.testing.assert_frame_equal(f, want.frame.reset_index(drop=True), check_dtype=False, check_exact=True)

    # the summary: strict JSON, the same numbers as the API's run, and what was printed
    s = _strict_json((tmp_path / "o" / "summary.json").read_text())
    assert set(s) == set(want.summary)
    for k, v in want.summary.items():
        if k == "wall_time_s":
            assert isinstance(s[k], float) and s[k] > 0
        else:
            assert s[k] == v, k
    printed = _printed(r.stdout)
    assert set(printed) == set(SUMMARY_PRINTED)
    for k in SUMMARY_PRINTED:
        assert printed[k] == pytest.approx(s[k], abs=0.5e-4), k  # printed with 4 decimals
    assert f"{s['steps']} steps" in r.stdout

    # the plot: 12 x 10 in at 110 dpi, and not blank: the six panels' lines in the default
    # colour cycle cover a visible share of the image
    img = mpimg.imread(tmp_path / "o" / "plot.png")
    assert img.shape[:2] == (1100, 1320)
    rgb = img[..., :3]
    assert (rgb.min(axis=2) < 0.9).mean() > 0.02  # ink: axes, text and lines
    c0 = np.array([0x1F, 0x77, 0xB4]) / 255.0  # matplotlib's first line colour
    c1 = np.array([0xFF, 0x7F, 0x0E]) / 255.0
    for c in (c0, c1):
        assert (np.abs(rgb - c).max(axis=2) < 0.05).sum() > 2000, c  # six/three panels draw in it


def test_simulate_parquet_and_switching(runs, lab):
    r, tmp_path = runs["switching"]
    assert r.returncode == 0, r.stderr
    assert "[switching]" in r.stdout and "wrote trace: t.parquet" in r.stdout
    want = ct.simulate(ct.config_for_test(lab, 6), fidelity="switching")
    got = pd.read_parquet(tmp_path / "t.parquet")
    pd.testing.assert_frame_equal(got, want.frame.reset_index(drop=True), check_exact=True)
    s = _strict_json((tmp_path / "s.json").read_text())
    assert s["switching_freq_rot_hz"] == want.summary["switching_freq_rot_hz"]
    # README: 24-28 kHz for the rotational motor with the designed gains (test 6's recipe)
    assert 24e3 <= s["switching_freq_rot_hz"] <= 28e3
    line = next(x for x in r.stdout.splitlines() if x.strip().startswith("switching_freq_rot_hz"))
    assert float(line.split()[-1]) == pytest.approx(s["switching_freq_rot_hz"], abs=0.5)
    # the averaged and the switching runs of test 6 agree within the README's 0.04 deg
    avg = ct.simulate(ct.config_for_test(lab, 6), fidelity="averaged").summary
    assert s["final_wrap_angle_deg"] == pytest.approx(avg["final_wrap_angle_deg"], abs=0.04)


def _config(path: Path, extra_cap: str) -> Path:
    lab = bundled_lab_path()
    rel = os.path.relpath(lab, path.parent)
    path.write_text((lab / "machine.toml").read_text() + "\n[model]\n"
                    + f'\n[recipe]\ncam_sheet = "{rel}/cam/cam_low.xlsx"\n'
                    + f'\n[cap]\ntester_dir = "{rel}/torque_char"\n{extra_cap}\n')
    return path


def test_simulate_summary_of_a_run_that_never_stops_has_nulls(runs):
    """alpha 0.05: the thread's torque never reaches the stall, so the stop and everything
    timed from it are NaN in the API and null in the JSON."""
    r, tmp_path = runs["weak"]
    cfg = tmp_path / "weak.toml"
    assert r.returncode == 0, r.stderr
    text = (tmp_path / "s.json").read_text()
    assert "NaN" not in text
    s = _strict_json(text)
    want = ct.simulate(ct.load_config(cfg), fidelity="averaged").summary
    nan_keys = {k for k, v in want.items() if isinstance(v, float) and math.isnan(v)}
    assert nan_keys == {"closure_time_ms", "closure_torque_Nm", "t_stop_s", "cycle_time_s"}
    assert {k for k, v in s.items() if v is None} == nan_keys
    assert s["stalled"] is False
    assert s["final_wrap_angle_deg"] == want["final_wrap_angle_deg"]
    assert math.isnan(_printed(r.stdout)["t_stop_s"])


def test_simulate_plot_draws_the_run(tmp_path, lab, monkeypatch):
    """The plot's axes hold the run's own data: height and its reference, angle, speed and
    its reference, both rotational torques, the vertical torque, and the spiral graph from
    contact to stop with the thread line of the container's pitch through its last point."""
    figs = []
    real = plots_mod.save_figure

    def hook(fig, path, dpi=110):
        figs.append(fig)
        fig.canvas.draw()  # render before closing, so the data are as drawn
        data = [[(ln.get_xdata().copy(), ln.get_ydata().copy(), ln.get_linestyle()) for ln in ax.get_lines()] for ax in fig.axes]
        figs[-1] = data
        return real(fig, path, dpi)

    monkeypatch.setattr(plots_mod, "save_figure", hook)
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--test", "6", "--plot", "p.png"]) == 0
    assert (tmp_path / "p.png").stat().st_size > 0
    (axes,) = figs
    res = ct.simulate(ct.config_for_test(lab, 6), fidelity="averaged")
    fr, s = res.frame, res.summary
    t = fr["time_s"].to_numpy()
    panels = {  # axes in reading order: (0,0) (0,1) (1,0) (1,1) (2,0) (2,1)
        0: ["head_height_mm", "head_height_ref_mm"], 1: ["head_angle_deg"], 2: ["head_speed_rpm", "rot_speed_ref_rpm"],
        3: ["rot_torque_Nm", "load_torque_Nm"], 4: ["vert_torque_Nm"],
    }
    assert len(axes) == 6
    for i, cols in panels.items():
        assert len(axes[i]) == len(cols), i
        for (x, y, _), c in zip(axes[i], cols, strict=True):
            np.testing.assert_array_equal(x, t)
            np.testing.assert_array_equal(y, fr[c].to_numpy())
    (xw, yh, _), (xt, yt, ls) = axes[5]
    m = (t >= s["t_contact_s"]) & (t <= s["t_stop_s"])
    np.testing.assert_array_equal(xw, fr["wrap_angle_deg"].to_numpy()[m])
    np.testing.assert_array_equal(yh, fr["head_height_mm"].to_numpy()[m])
    assert ls == "--"
    pitch = ct.config_for_test(lab, 6).machine.container.thread_pitch_mm
    # the thread line: height falls one pitch per turn towards the final point
    slope = np.polyfit(xt, yt, 1)[0]
    assert slope == pytest.approx(-pitch / 360.0, rel=1e-9)
    assert np.interp(xw[-1], xt, yt) == pytest.approx(yh[-1], abs=1e-9)


# --- capper-tune diagnose -----------------------------------------------------------------


@pytest.mark.slow  # measured 5-6 min on the shared 2-core machine (campaign 67 s, fit 200 trials 105 s, 8 candidates)
def test_diagnose_command_on_a_small_synthetic_campaign(tmp_path):
    """Three tests (two low, one high) with a planted viscous friction, 8 trials per candidate:
    exit 0, every output path printed and written, and a report whose numbers hold together
    (which candidate wins with so few trials is not asserted here; see
    test_diagnose_synthetic.py)."""
    from capper_tune.twin.synthetic.campaign import generate_campaign

    generate_campaign(tmp_path / "lab", effect="viscous_friction", effect_params={"b_Nms_per_rad": 0.006}, seed=2,
                      n_low=2, n_high=1, model_overrides={"rot_kp": 0.0177, "rot_ki": 1.12, "speed_dist_amp_rpm": 11.6})
    r = _cli("diagnose", "--data", "lab", "--test", "1", "--trials", "8", "--max-effects", "1",
             "--storage", f"sqlite:///{tmp_path}/s.db", "--report", "out/r.json", "--plots", "out/plots", cwd=tmp_path, timeout=1800)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert "wrote report: out/r.json" in lines
    plots = [ln.split(": ", 1)[1] for ln in lines if ln.startswith("wrote plot: ")]
    assert sorted(Path(p).name for p in plots) == ["evidence.png", "residual_correlations.png", "residuals_time.png", "torque_vs_angle.png"]
    for p in plots:
        img = mpimg.imread(tmp_path / p)
        assert img.shape[0] > 300 and img.shape[1] > 300
        assert (img[..., :3].min(axis=2) < 0.9).mean() > 0.01  # not blank
    rep = _strict_json((tmp_path / "out" / "r.json").read_text())
    assert rep["reference_test"] == 1
    assert [t["test"] for t in rep["tests"]] == [1, 2, 3]
    assert [t["series"] for t in rep["tests"]] == ["low", "low", "high"]
    names = [c["name"] for c in rep["candidates"]]
    assert len(names) == len(set(names)) >= 8  # every named effect was tried
    # top_load_friction requires axial_load: tried with it (also a candidate by itself)
    assert "axial_load" in names and set(next(c for c in rep["candidates"] if c["name"] == "top_load_friction")["with"]) == {"axial_load"}
    acc = [c for c in rep["candidates"] if c["accepted"]]
    assert [n for c in acc for n in (*c.get("with", {}), c["name"])] == rep["accepted"] and len(acc) <= 1
    assert set(rep["final_model"]["effects"]) == set(rep["accepted"])
    for c in acc:  # an accepted candidate clears both thresholds and is the best by evidence
        assert c["evidence"] >= rep["thresholds"]["evidence"] and c["delta_bic"] <= rep["thresholds"]["delta_bic"]
        assert c["evidence"] == max(x["evidence"] for x in rep["candidates"])
        assert rep["final_model"]["effects"][c["name"]] == c["params"]
    # the summary is the mean absolute error over the tests of each series, before and after
    for grp, keep in (("low", ("low",)), ("high", ("high",)), ("all", ("low", "high"))):
        for w in ("before", "after"):
            for k, v in rep["summary"][grp][w].items():
                vals = [abs(t[w][k]) for t in rep["tests"] if t["series"] in keep]
                assert v == pytest.approx(np.mean(vals), rel=1e-9), (grp, w, k)
    # the printed table is the report's
    row1 = next(ln for ln in lines if re.match(r"^\s+1\s+low\s", ln)).split()
    t1 = rep["tests"][0]
    assert float(row1[2]) == pytest.approx(t1["before"]["final_angle_error_deg"], abs=0.5e-3)
    assert float(row1[3]) == pytest.approx(t1["after"]["final_angle_error_deg"], abs=0.5e-3)
