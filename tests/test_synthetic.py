"""Synthetic campaigns (capper_tune.twin.synthetic): the lab formats, determinism, and the
alignment's recovery of the planted truth.

Tolerances of the alignment checks against the truth:

- cam angle 0 (trigger offset): 2 ms; angle-counter offset at contact: 1 deg; final wrap
  angle: 1 deg of the noiseless simulation. Measured: < 0.001 ms, <= 0.009 deg and
  <= 0.022 deg on every generated test (seeds 0, 1, 10-15, null and top_load_friction).
- thread engagement: 10 deg per test, and 4 deg for the mean absolute error of a campaign.
  Measured (detected - true) on 120 tests (seeds 10-12, null and top_load_friction):
  null mean +1.0 deg, sd 2.5 deg, worst +9.0 deg (high series); top_load_friction mean
  +0.4 deg, sd 2.1 deg, worst +5.5 deg. On the seed-1 campaigns used here: worst +8.3 /
  +4.6 deg, mean absolute error 1.9 / 1.7 deg. The spread comes from the smooth onset of
  the fitted characteristic f (it starts at f(0) = 0, without the tester's engagement
  step, and rises only ~0.14 Nm over its first 45 deg against 0.01 Nm of torque noise),
  and the high series covers 3 deg per sample; with top_load_friction the friction rises
  with the compression before the thread engages, which pulls the estimate earlier.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from capper_tune.errors import InputError
from capper_tune.identify.align import Alignment, align_trace
from capper_tune.io.campaign import Lab, bundled_lab_path, load_lab
from capper_tune.twin.synthetic._format import TRACE_HEADER
from capper_tune.twin.synthetic.campaign import NOISE, generate_campaign
from capper_tune.twin.synthetic.cli import main

TLF = {"stiffness_N_per_m": 6e4, "mu_r_m": 2e-3}


def _align_all(lab: Lab) -> dict[int, Alignment]:
    return {n: align_trace(lab.trace(n), lab.row(n), lab.machine, lab.cam(n)) for n in lab.tests}


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict, Lab, dict]]:
    out = {}
    for case, kw in (("null", {}), ("tlf", {"effect": "top_load_friction", "effect_params": TLF})):
        d = tmp_path_factory.mktemp(f"syn_{case}")
        truth = generate_campaign(d, seed=1, **kw)
        lab = load_lab(d)
        out[case] = (d, truth, lab, _align_all(lab))
    return out


@pytest.fixture(scope="module")
def null(campaigns: dict) -> tuple[Path, dict, Lab, dict]:
    return campaigns["null"]


# --------------------------------------------------------------------------------------
# the campaign loads and the alignment recovers the truth
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["null", "tlf"])
def test_campaign_loads_and_every_test_aligns(campaigns: dict, case: str) -> None:
    d, truth, lab, als = campaigns[case]
    assert lab.tests == list(range(1, 21))
    assert [lab.series(n) for n in lab.tests] == ["low"] * 10 + ["high"] * 10
    assert sorted(lab.tester) == ["A", "B", "C", "D", "E"]
    assert set(lab.reopen) == {lab.row(n).sample for n in lab.tests}
    assert set(als) == set(lab.tests)
    assert (d / "truth.json").is_file()
    assert json.loads((d / "truth.json").read_text()) == json.loads(json.dumps(truth))
    assert truth["effect"] == (None if case == "null" else "top_load_friction")
    assert truth["effect_params"] == ({} if case == "null" else TLF)


@pytest.mark.parametrize("case", ["null", "tlf"])
def test_alignment_recovers_planted_truth(campaigns: dict, case: str) -> None:
    _, truth, lab, als = campaigns[case]
    eng_err = []
    for n, al in als.items():
        t = truth["tests"][str(n)]
        assert abs(al.t_cam0_s - t["t_cam0_s"]) <= 2e-3, n
        assert abs(math.degrees(al.angle_offset_rad) - t["angle_offset_deg"]) <= 1.0, n
        assert abs(math.degrees(al.final_wrap_angle_rad) - t["final_wrap_angle_deg"]) <= 1.0, n
        e = math.degrees(al.engagement_angle_rad) - t["engagement_angle_deg"]
        assert abs(e) <= 10.0, (n, e)
        eng_err.append(e)
        # the other events agree with the noiseless simulation too
        assert abs(al.t_contact_s - t["t_contact_s"]) <= 1e-3, n
        assert abs(al.t_slowing_s - t["t_slowing_s"]) <= 1e-3, n
        assert abs(al.t_stop_s - t["t_stop_s"]) <= 2e-3, n
        assert abs(al.closure_torque_Nm - t["closure_torque_Nm"]) <= 0.01, n
    assert float(np.mean(np.abs(eng_err))) <= 4.0


def test_truth_draws_cover_their_ranges(null: tuple) -> None:
    _, truth, _, _ = null
    tests = truth["tests"].values()
    cam0 = [t["t_cam0_s"] for t in tests]
    eng = [t["engagement_angle_deg"] for t in tests]
    assert min(cam0) >= 0.05 and max(cam0) <= 0.2
    assert min(eng) >= 20.0 and max(eng) <= 90.0
    assert len({round(c, 5) for c in cam0}) > 10  # a different trigger per test
    for t in tests:
        assert t["alpha"] == pytest.approx(1.15 * t["lot_factor"])
        assert abs(math.log(t["lot_factor"])) < 5 * 0.03
    assert truth["model_settings"]["speed_dist_per_rev"] == 2.0
    assert truth["model_settings"]["rot_ref_ramp_rpm_per_s"] == pytest.approx(28647.89, rel=1e-6)


def test_planted_effect_reaches_the_traces(campaigns: dict) -> None:
    """Same seed, same draws: only the effect differs, and it shows in the measurements."""
    _, t0, _, a0 = campaigns["null"]
    _, t1, _, a1 = campaigns["tlf"]
    for n in range(1, 21):
        for k in ("engagement_angle_deg", "t_cam0_s", "counter_offset_deg", "alpha"):
            assert t0["tests"][str(n)][k] == t1["tests"][str(n)][k]
    d_final = [math.degrees(a1[n].final_wrap_angle_rad - a0[n].final_wrap_angle_rad) for n in a0]
    d_close = [(a1[n].closure_time_s - a0[n].closure_time_s) * 1e3 for n in a0]
    assert max(d_final[10:]) < -2.0  # high series: friction costs the head ~4 deg
    assert min(d_close) > 2.0  # every test closes later


# --------------------------------------------------------------------------------------
# the files round-trip in the lab formats
# --------------------------------------------------------------------------------------


def test_tester_files_latin1_crlf_decimal_commas(null: tuple) -> None:
    d, _, lab, _ = null
    real = (bundled_lab_path() / "torque_char" / "sample_A.txt").read_bytes().split(b"\r\n")
    for s in "ABCDE":
        raw = (d / "torque_char" / f"sample_{s}.txt").read_bytes()
        assert b"\xb0" in raw  # the degree sign: latin-1, not UTF-8
        with pytest.raises(UnicodeDecodeError):
            raw.decode("utf-8")
        text = raw.decode("latin-1")
        assert text.endswith("\r\n")
        assert "\n" not in text.replace("\r\n", "")  # CRLF everywhere
        lines = text.split("\r\n")[:-1]
        assert lines[0].encode() == real[0]
        assert lines[1] == real[1].decode("latin-1").replace("Sample: A", f"Sample: {s}")
        h = lines.index("Angle[deg];Torque[Nm]")
        rows = lines[h + 1 :]
        assert all(re.fullmatch(r"\d+,\d;-?\d+,\d{3}", r) for r in rows)
        ang = np.array([float(r.split(";")[0].replace(",", ".")) for r in rows])
        tq = np.array([float(r.split(";")[1].replace(",", ".")) for r in rows])
        assert ang[0] == 0.0 and np.allclose(np.diff(ang), 0.5)
        assert tq[-1] > 2.6 and (tq[:-1] <= 2.6).all()  # stops once torque passes 2.6 Nm
        c = lab.tester[s]
        assert np.allclose(c.angle_rad, np.radians(ang)) and np.allclose(c.torque_Nm, tq)
        assert c.speed_rad_s == pytest.approx(6 * 2 * math.pi / 60)
        assert c.axial_load_N == pytest.approx(10.0)


def _decimals(line: str) -> list[int]:
    return [len(f.split(".")[1]) if "." in f else 0 for f in line.split(",")]


def test_trace_header_and_format_match_the_real_exports(null: tuple) -> None:
    d, _, lab, _ = null
    real = (bundled_lab_path() / "runs" / "test_06.csv").read_text().splitlines()
    header = real[3]
    assert [name for name, _, _ in TRACE_HEADER] == header.split(",")
    assert len(header.split(",")) == 12
    assert all(re.fullmatch(r"[a-z ]+ \[[A-Za-z/]+\]", c) for c in header.split(","))
    for n in (1, 11):
        raw = (d / "runs" / f"test_{n:02d}.csv").read_bytes()
        assert b"\r" not in raw and raw.endswith(b"\n")
        lines = raw.decode("ascii").splitlines()
        assert lines[0] == real[0]
        assert lines[1] == f"# test: {n}"
        assert lines[2] == real[2]
        assert lines[3] == header
        assert all(_decimals(ln) == _decimals(real[4]) for ln in lines[4:])
        period = lab.row(n).cam_speed_deg_s
        assert len(lines) - 4 == round((360.0 / period + 0.2) / 1e-3)  # cycle + 0.2 s
        tr = lab.trace(n)
        assert tr.test == n and tr.sample_period_s == pytest.approx(1e-3)
    # the first sample is the idle machine, before cam angle 0
    f = lab.trace(1).frame
    assert f["ref_rot_speed_rad_s"].iloc[0] == 0.0
    assert f["ref_height_m"].iloc[0] == pytest.approx(0.045)


def test_trace_noise_has_the_real_lab_size(null: tuple) -> None:
    """Robust (second-difference) noise of the idle segment, per channel, in file units."""
    d, truth, _, _ = null
    lines = (d / "runs" / "test_03.csv").read_text().splitlines()[4:]
    x = np.array([[float(v) for v in ln.split(",")] for ln in lines])
    n_idle = int(truth["tests"]["3"]["t_cam0_s"] / 1e-3)
    for j, (name, dec, sigma) in enumerate(TRACE_HEADER):
        d2 = np.diff(x[:n_idle, j], 2)
        est = 1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0)
        if sigma >= 10.0**-dec:  # resolvable at the file's decimals
            assert 0.6 * sigma <= est <= 1.5 * sigma, name
        elif name != "time [s]":
            assert est <= 10.0**-dec, name
    assert NOISE["rotational torque [Nm]"] == 0.01


def test_plan_and_machine_copied(null: tuple) -> None:
    d, _, lab, _ = null
    real = (bundled_lab_path() / "tests.csv").read_text().splitlines()
    mine = (d / "tests.csv").read_text().splitlines()
    assert mine[0] == real[0]
    assert mine[1:] == real[1:]  # same recipe (set slowing torque 0.6 Nm) as the lab
    for name in ("machine.toml", "cam/cam_low.xlsx", "cam/cam_high.xlsx"):
        assert (d / name).read_bytes() == (bundled_lab_path() / name).read_bytes()
    assert lab.cam(1).cam_speed_rad_s == pytest.approx(math.radians(180))
    assert lab.cam(11).gearing_factor == 12.5


# --------------------------------------------------------------------------------------
# determinism, inputs, command line
# --------------------------------------------------------------------------------------


def _tree(root: Path) -> dict[str, str]:
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in ("truth.json",)
    }


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    kw = {"n_low": 1, "n_high": 1, "seed": 7, "true_slowing_torque_Nm": 0.7}
    t1 = generate_campaign(tmp_path / "a", **kw)
    t2 = generate_campaign(tmp_path / "b", **kw)
    t3 = generate_campaign(tmp_path / "c", **{**kw, "seed": 8})
    assert _tree(tmp_path / "a") == _tree(tmp_path / "b")
    assert t1["tests"] == t2["tests"]
    assert t1["tests"]["1"]["t_cam0_s"] != t3["tests"]["1"]["t_cam0_s"]
    a, c = _tree(tmp_path / "a"), _tree(tmp_path / "c")
    assert a["runs/test_01.csv"] != c["runs/test_01.csv"]
    assert t1["slowing_torque_true_Nm"] == 0.7 and t1["slowing_torque_set_Nm"] == 0.6
    # regenerating into the same folder replaces it
    generate_campaign(tmp_path / "a", **kw)
    assert _tree(tmp_path / "a") == _tree(tmp_path / "b")


def test_bad_inputs_are_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown effect"):
        generate_campaign(tmp_path / "x", effect="warp_drive")
    with pytest.raises(InputError, match="unknown parameter"):
        generate_campaign(tmp_path / "x", effect="viscous_friction", effect_params={"b": 1.0})
    with pytest.raises(InputError, match="without an effect"):
        generate_campaign(tmp_path / "x", effect_params={"b": 1.0})
    with pytest.raises(InputError, match="needs axial_load") as e:
        generate_campaign(tmp_path / "x", effect="top_load_friction", effect_params={"mu_r_m": 2e-3})
    assert e.value.key == "effects.top_load_friction"
    other = tmp_path / "not_synthetic"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="refusing to overwrite"):
        generate_campaign(other, n_low=1, n_high=0)
    assert (other / "notes.txt").read_text() == "keep me"
    with pytest.raises(InputError, match="template"):
        generate_campaign(bundled_lab_path() / "runs", n_low=1, n_high=0)


def test_friction_planted_with_its_axial_load(tmp_path: Path) -> None:
    """top_load_friction needs axial_load: given with ``also`` they are planted together,
    as the old three-parameter form plants them (the axial force reaches the traces)."""
    kw = {"effect": "top_load_friction", "effect_params": {"mu_r_m": 2e-3}, "also": {"axial_load": {"preload_N": 60.0}}}
    truth = generate_campaign(tmp_path / "a", n_low=1, n_high=0, seed=2, **kw)
    old = generate_campaign(tmp_path / "b", n_low=1, n_high=0, seed=2, effect="top_load_friction",
                            effect_params={"mu_r_m": 2e-3, "preload_N": 60.0})
    assert truth["tests"] == old["tests"]
    assert _tree(tmp_path / "a" / "runs") == _tree(tmp_path / "b" / "runs")
    generate_campaign(tmp_path / "c", n_low=1, n_high=0, seed=2)
    assert _tree(tmp_path / "c" / "runs") != _tree(tmp_path / "a" / "runs")


def test_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    rc = main([str(out), "--effect", "viscous_friction", "--param", "b_Nms_per_rad=0.002",
               "--seed", "1", "--n-low", "1", "--n-high", "1"])  # fmt: skip
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    assert truth["effect"] == "viscous_friction"
    assert truth["effect_params"] == {"b_Nms_per_rad": 0.002}
    assert load_lab(out).tests == [1, 2]
    assert "wrote 2 tests" in capsys.readouterr().out
    assert main([str(tmp_path / "bad"), "--effect", "nope"]) == 2
