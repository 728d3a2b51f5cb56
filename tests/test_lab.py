"""Tests of the lab loaders: the bundled files, malformed copies, property tests."""

from __future__ import annotations

import io
import math
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import openpyxl
import pandas as pd
import pytest
from capper_tune.errors import CapperError, InputError, SimulationError
from capper_tune.io.cam import Cam, load_cam
from capper_tune.io.campaign import Lab, bundled_lab_path, load_lab
from capper_tune.io.machine import Machine, load_machine, machine_from_mapping
from capper_tune.io.plan import TestRow, load_reopen, load_test_plan
from capper_tune.io.tester import load_tester_curve, parse_tester_curve
from capper_tune.io.trace import FRAME_COLUMNS, load_trace, parse_trace
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

HashFn = Callable[[Path], dict[str, str]]


@pytest.fixture(scope="module")
def lab() -> Lab:
    return load_lab()


def _machine_dict() -> dict:
    import tomllib

    return tomllib.loads((bundled_lab_path() / "machine.toml").read_text())


# ---------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------


def test_input_error_format_one_line() -> None:
    e = InputError("not a number:\n 'abc'", path="tests.csv", line=4, column="cam_speed_deg_s")
    assert str(e) == "tests.csv: line 4, column 'cam_speed_deg_s': not a number: 'abc'"
    assert (e.path, e.line, e.column, e.key) == ("tests.csv", 4, "cam_speed_deg_s", None)
    k = InputError("unknown key", path=Path("m.toml"), key="rotational.motor.pole_pairz")
    assert str(k) == "m.toml: key 'rotational.motor.pole_pairz': unknown key"
    assert str(InputError("bad")) == "bad"
    c = InputError("height is text", path="cam.xlsx", cell="B57")
    assert str(c) == "cam.xlsx: cell B57: height is text"
    assert isinstance(e, CapperError)
    e2 = pickle.loads(pickle.dumps(e))
    assert str(e2) == str(e) and e2.line == 4
    s = SimulationError("diverged", t=0.5, signal="omega")
    assert (s.t, s.signal) == (0.5, "omega") and "diverged" in str(s)
    assert pickle.loads(pickle.dumps(s)).signal == "omega"


# ---------------------------------------------------------------------------------------
# the bundled lab
# ---------------------------------------------------------------------------------------


def test_machine_values(lab: Lab) -> None:
    m = lab.machine
    assert m.rotational.motor.pole_pairs == 5
    assert m.rotational.motor.torque_constant_Nm_per_A == pytest.approx(0.9)
    assert m.rotational.mechanics.head_inertia_kgm2 == pytest.approx(2.0e-4)
    assert m.rotational.mechanics.no_load_torque_Nm == pytest.approx(0.04)
    assert m.rotational.mechanics.current_limit_A == pytest.approx(2.1)
    assert m.vertical.motor.pole_pairs == 4
    assert m.vertical.mechanics.moving_mass_kg == pytest.approx(7.6)
    assert m.vertical.mechanics.screw_lead_m == pytest.approx(0.010)
    assert m.vertical.mechanics.axis == "vertical, head moves down to cap"
    assert m.drive.encoder_counts_per_rev == 1048576
    assert isinstance(m.drive.encoder_counts_per_rev, int)
    assert m.drive.dc_bus_V == pytest.approx(560.0)
    assert m.container.neck_finish == "PCO1881"
    assert m.container.thread_pitch_m == pytest.approx(2.7e-3)
    assert m.container.thread_starts == 1
    assert m.container.contact_height_m == pytest.approx(4.6e-3)
    assert m.rotational.total_inertia_kgm2 == pytest.approx(3.1e-4)
    # frozen
    with pytest.raises(AttributeError):
        m.drive.dc_bus_V = 1.0  # type: ignore[misc]
    # round trip through the mapping form
    assert machine_from_mapping(m.to_mapping()) == m


def test_plan_values(lab: Lab) -> None:
    assert lab.tests == list(range(1, 21))
    assert len(lab.plan) == 20
    r = lab.plan.row(6)
    assert isinstance(r, TestRow)
    assert (r.series, r.sample, r.cam_sheet) == ("low", "P06", "cam_low.xlsx")
    assert r.cam_speed_rad_s == pytest.approx(math.pi)
    assert r.closure_speed_rad_s == pytest.approx(2 * math.pi)
    assert r.rotation_start_cam_rad == pytest.approx(math.pi / 4)
    assert r.head_speed_rad_s == pytest.approx(10 * math.pi)
    h = lab.plan.row(15)
    assert h.series == "high" and h.gearing_factor == 12.5 and h.closure_speed_rpm == 90
    assert h.cam_speed_rad_s == pytest.approx(math.radians(240))
    assert lab.series(3) == "low" and lab.series(20) == "high"


def test_reopen_values(lab: Lab) -> None:
    assert len(lab.reopen) == 20
    assert lab.reopen["P01"] == pytest.approx(1.54)
    assert lab.reopen["P20"] == pytest.approx(1.63)


def test_cam_values(lab: Lab) -> None:
    assert set(lab.cams) == {"cam_low.xlsx", "cam_high.xlsx"}
    low, high = lab.cams["cam_low.xlsx"], lab.cams["cam_high.xlsx"]
    assert low.cam_speed_rad_s == pytest.approx(math.radians(180))
    assert high.cam_speed_rad_s == pytest.approx(math.radians(240))
    assert (low.gearing_factor, high.gearing_factor) == (10, 12.5)
    assert len(low.angle_rad) == 721  # rows 6..726, 0..360 deg in 0.5 deg
    assert low.angle_rad[-1] == pytest.approx(2 * math.pi)
    assert low.height_m.max() == pytest.approx(0.045)
    assert low.height_m.min() == pytest.approx(-0.0026)
    assert high.height_m.min() == pytest.approx(-0.0022)
    # height_at: cam angle 45 deg at 180 deg/s -> t = 0.25 s -> 25.2 mm (table value)
    w = low.cam_speed_rad_s
    assert low.height_at(np.array([0.25]), w)[0] == pytest.approx(0.0252)
    # held at the table ends
    assert low.height_at(np.array([-1.0, 10.0]), w) == pytest.approx([0.045, 0.045])
    # contact between the table rows 105.0 (4.6092 mm) and 105.5 deg (4.576 mm)
    tc = low.contact_time_s(0.0046, w)
    phi = math.degrees(tc * w)
    assert 105.0 < phi < 105.5
    assert phi == pytest.approx(105.0 + 0.5 * (4.6092 - 4.6) / (4.6092 - 4.576))


def test_tester_values(lab: Lab) -> None:
    assert sorted(lab.tester) == ["A", "B", "C", "D", "E"]
    a = lab.tester["A"]
    assert a.meta["Speed"] == "6 rpm" and a.meta["Axial load"] == "10 N"
    assert a.meta["Closure"] == "PCO1881 CSD"
    assert a.speed_rad_s == pytest.approx(0.2 * math.pi)
    assert a.axial_load_N == pytest.approx(10.0)
    assert len(a.angle_rad) == 1216
    assert a.angle_rad[0] == 0.0
    assert a.angle_rad[1] == pytest.approx(math.radians(0.5))
    assert a.angle_rad[-1] == pytest.approx(math.radians(607.5))
    assert a.torque_Nm[0] == pytest.approx(-0.004)
    assert a.torque_Nm[-1] == pytest.approx(2.621)
    # every curve engages within the first 90 degrees
    for c in lab.tester.values():
        assert 0 < c.onset_rad < math.radians(90)
    assert not a.angle_rad.flags.writeable


def test_trace_units_and_values(lab: Lab) -> None:
    tr = lab.trace(1)
    assert lab.trace(1) is tr  # cached
    assert tr.test == 1
    assert tr.meta["test"] == "1" and tr.meta["sample_period_s"] == "0.001"
    assert list(tr.frame.columns) == list(FRAME_COLUMNS)
    assert all(tr.frame[c].dtype == np.float64 for c in FRAME_COLUMNS)
    assert len(tr.frame) == 2200
    assert tr.sample_period_s == pytest.approx(1e-3)
    raw = pd.read_csv(bundled_lab_path() / "runs" / "test_01.csv", comment="#")
    f = tr.frame
    # 5242880 count/s = 300 rpm = 31.4159 rad/s
    assert raw["ref rotational speed [count/s]"].max() == 5242880
    assert f["ref_rot_speed_rad_s"].max() == pytest.approx(31.4159, abs=1e-4)
    np.testing.assert_allclose(f["rot_speed_rad_s"], raw["rotational speed [rpm]"] * 2 * np.pi / 60)
    np.testing.assert_allclose(f["rot_angle_rad"], np.deg2rad(raw["rotational angle [deg]"]))
    np.testing.assert_allclose(f["height_m"], raw["vertical position [mm]"] * 1e-3)
    np.testing.assert_allclose(f["vert_speed_m_s"], raw["vertical speed [mm/s]"] * 1e-3)
    np.testing.assert_allclose(f["rot_torque_Nm"], raw["rotational torque [Nm]"])
    np.testing.assert_allclose(f["iq_ref_rot_A"], raw["ref iq rotational [A]"])
    # the vertical speed command in counts/s becomes m/s through the 10 mm lead:
    # -25926028 count/s * 0.010 m / 1048576 = -0.24725 m/s; it matches the measured speed
    i = int(np.argmin(f["ref_vert_speed_m_s"]))
    assert f["ref_vert_speed_m_s"].iloc[i] == pytest.approx(
        raw["ref vertical speed [count/s]"].iloc[i] * 0.010 / 1048576
    )
    assert f["ref_vert_speed_m_s"].iloc[i] == pytest.approx(f["vert_speed_m_s"].iloc[i], rel=0.02)


def test_every_bundled_trace_loads(lab: Lab) -> None:
    for test in lab.tests:
        tr = lab.trace(test)
        assert tr.test == test
        assert np.isfinite(tr.frame.to_numpy()).all()


def test_plan_row_absent(lab: Lab) -> None:
    with pytest.raises(InputError, match=r"tests\.csv.*test 99"):
        lab.plan.row(99)
    with pytest.raises(InputError, match=r"tests\.csv.*test 99"):
        lab.trace(99)


def test_not_a_lab_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"machine\.toml"):
        load_lab(tmp_path)
    with pytest.raises(InputError, match="not found"):
        load_lab(tmp_path / "nowhere")


def test_lab_without_reopen(lab_copy: Path) -> None:
    (lab_copy / "reopen.csv").unlink()
    assert load_lab(lab_copy).reopen == {}


def test_missing_trace_file(lab_copy: Path) -> None:
    (lab_copy / "runs" / "test_07.csv").unlink()
    lab = load_lab(lab_copy)
    with pytest.raises(InputError, match=r"test_07\.csv"):
        lab.trace(7)


# ---------------------------------------------------------------------------------------
# machine mapping validation
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("rotational.motor", "rotor_inertia_kgm2", -1e-4, "positive"),
        ("rotational.mechanics", "head_inertia_kgm2", 0.0, "positive"),
        ("rotational.motor", "inductance_d_H", 0, "positive"),
        ("vertical.motor", "stator_resistance_ohm", -1.0, "positive"),
        ("vertical.motor", "pm_flux_linkage_Wb", 0.0, "positive"),
        ("vertical.motor", "torque_constant_Nm_per_A", float("nan"), "finite"),
        ("rotational.mechanics", "no_load_torque_Nm", -0.01, "negative"),
        ("rotational.mechanics", "current_limit_A", float("inf"), "finite"),
        ("vertical.mechanics", "moving_mass_kg", 0.0, "positive"),
        ("vertical.mechanics", "screw_lead_mm", -10.0, "positive"),
        ("drive", "dc_bus_V", 0.0, "positive"),
        ("drive", "encoder_counts_per_rev", 0, "positive"),
        ("drive", "encoder_counts_per_rev", 1048576.0, "integer"),
        ("rotational.motor", "pole_pairs", True, "integer"),
        ("container", "thread_pitch_mm", 0.0, "positive"),
        ("container", "thread_starts", 1.5, "integer"),
        ("container", "neck_finish", 1881, "string"),
        ("rotational.motor", "stator_resistance_ohm", "6 ohm", "number"),
    ],
)
def test_machine_mapping_bad_values(section: str, key: str, value: object, match: str) -> None:
    d = _machine_dict()
    node = d
    for part in section.split("."):
        node = node[part]
    node[key] = value
    with pytest.raises(InputError, match=match) as ei:
        machine_from_mapping(d, "machine.toml")
    assert ei.value.key == f"{section}.{key}"
    assert "machine.toml" in str(ei.value)


def test_machine_mapping_keys() -> None:
    d = _machine_dict()
    d["rotational"]["motor"]["pole_pairz"] = d["rotational"]["motor"].pop("pole_pairs")
    with pytest.raises(InputError, match="did you mean 'pole_pairs'") as ei:
        machine_from_mapping(d, "machine.toml")
    assert ei.value.key == "rotational.motor.pole_pairz"

    d = _machine_dict()
    del d["vertical"]["mechanics"]["moving_mass_kg"]
    with pytest.raises(InputError, match="missing key") as ei:
        machine_from_mapping(d, "machine.toml")
    assert ei.value.key == "vertical.mechanics.moving_mass_kg"

    d = _machine_dict()
    del d["drive"]
    with pytest.raises(InputError, match="missing section") as ei:
        machine_from_mapping(d)
    assert ei.value.key == "drive"

    d = _machine_dict()
    d["drive"] = 5
    with pytest.raises(InputError, match="table") as ei:
        machine_from_mapping(d)
    assert ei.value.key == "drive"

    d = _machine_dict()
    d["model"] = {"fidelity": "averaged"}
    with pytest.raises(InputError, match="unknown key") as ei:
        machine_from_mapping(d)
    assert ei.value.key == "model"
    m = machine_from_mapping(d, extra_sections=("model", "recipe", "cap"))
    assert isinstance(m, Machine)
    # the optional axis description may be left out
    d = _machine_dict()
    del d["vertical"]["mechanics"]["axis"]
    assert machine_from_mapping(d).vertical.mechanics.axis is None


# ---------------------------------------------------------------------------------------
# malformed copies: one planted defect each, the rest of the folder untouched
# ---------------------------------------------------------------------------------------


def _plant(root: Path, rel: str, new: bytes, tree_hash: HashFn) -> tuple[Path, dict[str, str]]:
    before = tree_hash(root)
    p = root / rel
    p.write_bytes(new)
    expected = tree_hash(root)
    changed = {k for k in before if before[k] != expected.get(k)}
    assert changed == {rel}
    return p, expected


def _replace(root: Path, rel: str, old: str, new: str, count: int = 1) -> bytes:
    text = (root / rel).read_bytes().decode("latin-1")
    assert old in text, old
    return text.replace(old, new, count).encode("latin-1")


def _replace_line(root: Path, rel: str, line: int, new: str) -> bytes:
    lines = (root / rel).read_bytes().decode("latin-1").split("\n")
    lines[line - 1] = new
    return "\n".join(lines).encode("latin-1")


def _line(root: Path, rel: str, line: int) -> str:
    return (root / rel).read_bytes().decode("latin-1").split("\n")[line - 1]


def _check(
    exc: pytest.ExceptionInfo[InputError],
    name: str,
    *,
    line: int | None = None,
    column: str | None = None,
    key: str | None = None,
    cell: str | None = None,
) -> None:
    e = exc.value
    assert name in str(e)
    assert "\n" not in str(e)
    if line is not None:
        assert e.line == line, str(e)
        assert f"line {line}" in str(e)
    if column is not None:
        assert e.column == column, str(e)
    if key is not None:
        assert e.key == key, str(e)
    if cell is not None:
        assert e.cell == cell, str(e)
        assert f"cell {cell}" in str(e)


TOML = "machine.toml"


@pytest.mark.parametrize(
    ("old", "new", "key", "line", "column", "match"),
    [
        (
            "head_inertia_kgm2 = 2.0e-4",
            "head_inertia_kgm2 = -2.0e-4",
            "rotational.mechanics.head_inertia_kgm2",
            None,
            None,
            "positive",
        ),
        ("pole_pairs = 5", "pole_pairz = 5", "rotational.motor.pole_pairz", None, None, "unknown"),
        (
            "dc_bus_V = 560.0\n",
            "dc_bus_V = 560.0\nbus_ripple_V = 3.0\n",
            "drive.bus_ripple_V",
            None,
            None,
            "unknown",
        ),
        ("moving_mass_kg = 7.6\n", "", "vertical.mechanics.moving_mass_kg", None, None, "missing"),
        (
            "inductance_q_H = 0.025",
            "inductance_q_H = 0.0",
            "vertical.motor.inductance_q_H",
            None,
            None,
            "positive",
        ),
        ("thread_pitch_mm = 2.7", "thread_pitch_mm = 2,7", None, 38, 20, "syntax"),
        ("[drive]", "[drive", None, 32, 7, "syntax"),
    ],
)
def test_machine_toml_malformed(
    lab_copy: Path,
    tree_hash: HashFn,
    old: str,
    new: str,
    key: str | None,
    line: int | None,
    column: int | None,
    match: str,
) -> None:
    p, expected = _plant(lab_copy, TOML, _replace(lab_copy, TOML, old, new), tree_hash)
    with pytest.raises(InputError, match=match) as ei:
        load_machine(p)
    _check(ei, TOML, key=key, line=line)
    if column is not None:
        assert ei.value.column == column
    with pytest.raises(InputError, match=match):
        load_lab(lab_copy)
    assert tree_hash(lab_copy) == expected


PLAN = "tests.csv"


@pytest.mark.parametrize(
    ("line", "new", "column", "match"),
    [
        (5, "3,low,P03,cam_low.xlsx,180,10,60,0.6,45,2.1", "test", "duplicate test"),
        (5, "4,low,P04,cam_low.xlsx,abc,10,60,0.6,45,2.1", "cam_speed_deg_s", "not a number"),
        (8, "7,low,P07,cam_low.xlsx,180,10,-60,0.6,45,2.1", "closure_speed_rpm", "positive"),
        (8, "7,low,P07,cam_low.xlsx,180,10,60,0.6,-5,2.1", "rotation_start_cam_deg", "negative"),
        (8, "7,low,P07,cam_low.xlsx,180,10,60,0.6,45,inf", "current_limit_rot_A", "finite"),
        (8, "7,low,P07,cam_low.xlsx,180,nan,60,0.6,45,2.1", "gearing_factor", "finite"),
        (8, "7,low,P07,cam_low.xlsx,180,10,60,,45,2.1", "slowing_torque_Nm", "missing value"),
        (12, "11,high,P11,cam_mid.xlsx,240,12.5,90,0.6,45,2.1", "cam_sheet", "not found"),
        (3, "two,low,P02,cam_low.xlsx,180,10,60,0.6,45,2.1", "test", "integer"),
    ],
)
def test_tests_csv_malformed(
    lab_copy: Path, tree_hash: HashFn, line: int, new: str, column: str, match: str
) -> None:
    p, expected = _plant(lab_copy, PLAN, _replace_line(lab_copy, PLAN, line, new), tree_hash)
    with pytest.raises(InputError, match=match) as ei:
        load_test_plan(p, cam_dir=lab_copy / "cam")
    _check(ei, PLAN, line=line, column=column)
    with pytest.raises(InputError, match=match):
        load_lab(lab_copy)
    assert tree_hash(lab_copy) == expected


def test_tests_csv_missing_column(lab_copy: Path, tree_hash: HashFn) -> None:
    text = (lab_copy / PLAN).read_text()
    df = pd.read_csv(io.StringIO(text)).drop(columns=["slowing_torque_Nm"])
    p, expected = _plant(lab_copy, PLAN, df.to_csv(index=False).encode(), tree_hash)
    with pytest.raises(InputError, match="missing column") as ei:
        load_lab(lab_copy)
    _check(ei, PLAN, line=1, column="slowing_torque_Nm")
    assert tree_hash(lab_copy) == expected


def test_tests_csv_header_only(lab_copy: Path, tree_hash: HashFn) -> None:
    head = (lab_copy / PLAN).read_text().split("\n")[0] + "\n"
    p, _ = _plant(lab_copy, PLAN, head.encode(), tree_hash)
    with pytest.raises(InputError, match="no tests") as ei:
        load_test_plan(p)
    _check(ei, PLAN)


def test_reopen_malformed(lab_copy: Path, tree_hash: HashFn) -> None:
    rel = "reopen.csv"
    p, expected = _plant(lab_copy, rel, _replace_line(lab_copy, rel, 4, "P03,strong"), tree_hash)
    with pytest.raises(InputError, match="not a number") as ei:
        load_reopen(p)
    _check(ei, rel, line=4, column="opening_torque_Nm")
    p.write_bytes(_replace_line(lab_copy, rel, 4, "P02,1.5"))
    with pytest.raises(InputError, match="duplicate sample") as ei:
        load_lab(lab_copy)
    _check(ei, rel, line=4, column="sample")


# ----- traces -----------------------------------------------------------------------------

RUN = "runs/test_04.csv"
HEADER_LINE = 4  # three metadata lines, then the header


def _trace_err(lab_copy: Path, test: int = 4) -> pytest.ExceptionInfo[InputError]:
    lab = load_lab(lab_copy)
    with pytest.raises(InputError) as ei:
        lab.trace(test)
    return ei


def test_trace_truncated_mid_line(lab_copy: Path, tree_hash: HashFn) -> None:
    data = (lab_copy / RUN).read_bytes()
    cut = data.rfind(b",", 0, len(data) - 2)  # the file ends in the middle of a row
    p, expected = _plant(lab_copy, RUN, data[: cut - 2], tree_hash)
    ei = _trace_err(lab_copy)
    n_lines = p.read_bytes().count(b"\n") + 1
    _check(ei, "test_04.csv", line=n_lines)
    assert "truncated" in str(ei.value)
    assert tree_hash(lab_copy) == expected


def test_trace_truncated_inside(lab_copy: Path, tree_hash: HashFn) -> None:
    row = _line(lab_copy, RUN, 100)
    short = ",".join(row.split(",")[:7])
    _plant(lab_copy, RUN, _replace_line(lab_copy, RUN, 100, short), tree_hash)
    ei = _trace_err(lab_copy)
    _check(ei, "test_04.csv", line=100)
    assert "7 fields, expected 12" in str(ei.value)


@pytest.mark.parametrize(
    ("old", "new", "column", "match"),
    [
        (",rotational speed [rpm],", ",", "rotational speed", "missing channel"),
        ("rotational angle [deg]", "rot angle [deg]", "rotational angle", "missing channel"),
        (
            "rotational angle [deg]",
            "rotational angle [grad]",
            "rotational angle [grad]",
            "unknown unit",
        ),
        ("rotational angle [deg]", "rotational angle", "rotational angle", "unit"),
        ("rotational angle [deg]", "rotational angle [A]", "rotational angle [A]", "current"),
        ("vertical torque [Nm]", "rotational torque [Nm]", "rotational torque [Nm]", "duplicate"),
    ],
)
def test_trace_bad_header(
    lab_copy: Path, tree_hash: HashFn, old: str, new: str, column: str, match: str
) -> None:
    if old == ",rotational speed [rpm],":  # drop the whole column, consistently in every row
        df_text = (lab_copy / RUN).read_text().split("\n")
        out = []
        for i, ln in enumerate(df_text):
            if i >= HEADER_LINE - 1 and ln:
                parts = ln.split(",")
                del parts[10]
                ln = ",".join(parts)
            out.append(ln)
        data = "\n".join(out).encode()
    else:
        data = _replace(lab_copy, RUN, old, new)
    _plant(lab_copy, RUN, data, tree_hash)
    ei = _trace_err(lab_copy)
    assert match in str(ei.value)
    _check(ei, "test_04.csv", line=HEADER_LINE, column=column)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        (9, "nan", "not a finite number"),
        (3, "NaN", "not a finite number"),
        (4, "inf", "not a finite number"),
        (11, "-inf", "not a finite number"),
        (5, "abc", "not a number: 'abc'"),
        (5, "1,5", "fields"),
        (2, "", "missing value"),
    ],
)
def test_trace_bad_number(
    lab_copy: Path, tree_hash: HashFn, field: int, value: str, match: str
) -> None:
    line = 321
    parts = _line(lab_copy, RUN, line).split(",")
    parts[field] = value
    _plant(lab_copy, RUN, _replace_line(lab_copy, RUN, line, ",".join(parts)), tree_hash)
    ei = _trace_err(lab_copy)
    assert match in str(ei.value)
    header = _line(lab_copy, RUN, HEADER_LINE).split(",")
    _check(ei, "test_04.csv", line=line, column=header[field] if match != "fields" else None)


def test_trace_time_not_increasing(lab_copy: Path, tree_hash: HashFn) -> None:
    line = 1000
    prev = _line(lab_copy, RUN, line - 1).split(",")[0]
    parts = _line(lab_copy, RUN, line).split(",")
    parts[0] = prev
    _plant(lab_copy, RUN, _replace_line(lab_copy, RUN, line, ",".join(parts)), tree_hash)
    ei = _trace_err(lab_copy)
    assert "time not strictly increasing" in str(ei.value)
    _check(ei, "test_04.csv", line=line, column="time [s]")


def test_trace_swapped_rows(lab_copy: Path, tree_hash: HashFn) -> None:
    lines = (lab_copy / RUN).read_text().split("\n")
    lines[499], lines[500] = lines[500], lines[499]  # physical lines 500 and 501
    _plant(lab_copy, RUN, "\n".join(lines).encode(), tree_hash)
    ei = _trace_err(lab_copy)
    _check(ei, "test_04.csv", line=501, column="time [s]")


def test_trace_empty_file(lab_copy: Path, tree_hash: HashFn) -> None:
    _plant(lab_copy, RUN, b"", tree_hash)
    ei = _trace_err(lab_copy)
    assert "empty file" in str(ei.value)
    _check(ei, "test_04.csv")


def test_trace_header_without_rows(lab_copy: Path, tree_hash: HashFn) -> None:
    head = "\n".join((lab_copy / RUN).read_text().split("\n")[:HEADER_LINE]) + "\n"
    _plant(lab_copy, RUN, head.encode(), tree_hash)
    ei = _trace_err(lab_copy)
    assert "without data rows" in str(ei.value)
    _check(ei, "test_04.csv", line=HEADER_LINE)


def test_trace_metadata_only(lab_copy: Path, tree_hash: HashFn) -> None:
    head = "\n".join((lab_copy / RUN).read_text().split("\n")[:3]) + "\n"
    _plant(lab_copy, RUN, head.encode(), tree_hash)
    ei = _trace_err(lab_copy)
    assert "no header" in str(ei.value)


def test_trace_binary_garbage(lab_copy: Path, tree_hash: HashFn) -> None:
    rng = np.random.default_rng(7)
    data = (lab_copy / RUN).read_bytes()
    garbage = b"\xff\xfe\x00" + bytes(rng.integers(0, 256, 64, dtype=np.uint8))
    pos = data.index(b"\n0.500,") + 1
    _plant(lab_copy, RUN, data[:pos] + garbage + data[pos:], tree_hash)
    ei = _trace_err(lab_copy)
    assert "binary" in str(ei.value) or "UTF-8" in str(ei.value)
    _check(ei, "test_04.csv", line=data[:pos].count(b"\n") + 1)


def test_trace_rotation_never_starts(lab_copy: Path, tree_hash: HashFn) -> None:
    lines = (lab_copy / RUN).read_text().split("\n")
    for i in range(HEADER_LINE, len(lines)):
        if lines[i]:
            parts = lines[i].split(",")
            parts[7] = "0"
            lines[i] = ",".join(parts)
    _plant(lab_copy, RUN, "\n".join(lines).encode(), tree_hash)
    ei = _trace_err(lab_copy)
    assert "rotation never starts" in str(ei.value)
    _check(ei, "test_04.csv", column="ref rotational speed [count/s]")


def test_trace_metadata_disagrees(lab_copy: Path, tree_hash: HashFn) -> None:
    _plant(lab_copy, RUN, _replace(lab_copy, RUN, "# test: 4", "# test: 14"), tree_hash)
    ei = _trace_err(lab_copy)
    assert "file name" in str(ei.value)
    _check(ei, "test_04.csv", line=2, key="test")
    (lab_copy / RUN).write_bytes(_replace(lab_copy, RUN, "# test: 14", "# test: 4"))
    (lab_copy / RUN).write_bytes(
        _replace(lab_copy, RUN, "# sample_period_s: 0.001", "# sample_period_s: 0.002")
    )
    ei = _trace_err(lab_copy)
    _check(ei, "test_04.csv", line=3, key="sample_period_s")


def test_trace_blank_line_inside(lab_copy: Path, tree_hash: HashFn) -> None:
    _plant(lab_copy, RUN, _replace_line(lab_copy, RUN, 600, ""), tree_hash)
    ei = _trace_err(lab_copy)
    _check(ei, "test_04.csv", line=600)


def test_trace_crlf_and_trailing_blank_lines_ok(lab_copy: Path) -> None:
    lab = load_lab()
    ref = lab.trace(4).frame
    p = lab_copy / RUN
    p.write_bytes(p.read_bytes().replace(b"\n", b"\r\n") + b"\r\n\r\n")
    tr = load_trace(p, lab.machine)
    pd.testing.assert_frame_equal(tr.frame, ref)


# ----- torque tester ----------------------------------------------------------------------

TT = "torque_char/sample_C.txt"


def _tester_err(lab_copy: Path) -> pytest.ExceptionInfo[InputError]:
    with pytest.raises(InputError) as ei:
        load_lab(lab_copy)
    return ei


def test_tester_header_only(lab_copy: Path, tree_hash: HashFn) -> None:
    head = b"\r\n".join((lab_copy / TT).read_bytes().split(b"\r\n")[:3]) + b"\r\n"
    p, expected = _plant(lab_copy, TT, head, tree_hash)
    ei = _tester_err(lab_copy)
    assert "no data rows" in str(ei.value)
    _check(ei, "sample_C.txt", line=3)
    assert tree_hash(lab_copy) == expected


def test_tester_no_column_header(lab_copy: Path, tree_hash: HashFn) -> None:
    _plant(
        lab_copy, TT, _replace(lab_copy, TT, "Angle[deg];Torque[Nm]", "Winkel Moment"), tree_hash
    )
    ei = _tester_err(lab_copy)
    _check(ei, "sample_C.txt", line=4)


def test_tester_torque_never_rises(lab_copy: Path, tree_hash: HashFn) -> None:
    rng = np.random.default_rng(3)
    lines = (lab_copy / TT).read_bytes().decode("latin-1").split("\r\n")
    out = lines[:3]
    for ln in lines[3:]:
        if ln:
            ang = ln.split(";")[0]
            out.append(f"{ang};{rng.normal(0, 0.004):.3f}".replace(".", ","))
    _plant(lab_copy, TT, ("\r\n".join(out) + "\r\n").encode("latin-1"), tree_hash)
    ei = _tester_err(lab_copy)
    assert "never rises above the noise" in str(ei.value)
    _check(ei, "sample_C.txt")


@pytest.mark.parametrize(
    ("new", "match", "column"),
    [
        ("@@ ERROR 17 @@", "garbage line", None),
        ("12,5;0,1;7", "garbage line", None),
        ("12,5;nan", "not a finite number", "torque"),
        ("12,5;0.100", "not a number", "torque"),
        ("xx;0,100", "not a number", "angle"),
        ("3,0;0,001", "not strictly increasing", "angle"),
    ],
)
def test_tester_bad_line(
    lab_copy: Path, tree_hash: HashFn, new: str, match: str, column: str | None
) -> None:
    line = 30
    lines = (lab_copy / TT).read_bytes().decode("latin-1").split("\r\n")
    lines[line - 1] = new
    _plant(lab_copy, TT, "\r\n".join(lines).encode("latin-1"), tree_hash)
    ei = _tester_err(lab_copy)
    assert match in str(ei.value)
    _check(ei, "sample_C.txt", line=line, column=column)


def test_tester_sample_disagrees(lab_copy: Path, tree_hash: HashFn) -> None:
    _plant(lab_copy, TT, _replace(lab_copy, TT, "Sample: C ", "Sample: Q "), tree_hash)
    ei = _tester_err(lab_copy)
    _check(ei, "sample_C.txt", key="Sample")


# ----- cam sheets -------------------------------------------------------------------------

CAM = "cam/cam_high.xlsx"


def _edit_xlsx(path: Path, edit: Callable[[openpyxl.worksheet.worksheet.Worksheet], None]) -> bytes:
    wb = openpyxl.load_workbook(path)
    edit(wb.worksheets[0])
    buf = io.BytesIO()
    wb.save(buf)
    return buf.getvalue()


@pytest.mark.parametrize(
    ("cell", "value", "match"),
    [
        ("B2", None, "missing"),
        ("B2", "fast", "not a number"),
        ("B2", -240, "positive"),
        ("B3", "x12", "not a number"),
        ("B57", "4.5", "text"),
        ("A100", None, "missing"),
        ("A200", 10.0, "not strictly increasing"),
        ("A5", "Cam angle", "no unit"),
    ],
)
def test_cam_malformed(
    lab_copy: Path, tree_hash: HashFn, cell: str, value: object, match: str
) -> None:
    def edit(ws: openpyxl.worksheet.worksheet.Worksheet) -> None:
        ws[cell] = value

    data = _edit_xlsx(lab_copy / CAM, edit)
    p, expected = _plant(lab_copy, CAM, data, tree_hash)
    with pytest.raises(InputError, match=match) as ei:
        load_cam(p)
    _check(ei, "cam_high.xlsx", cell=cell)
    with pytest.raises(InputError, match=match):
        load_lab(lab_copy)
    assert tree_hash(lab_copy) == expected


def test_cam_not_xlsx(lab_copy: Path, tree_hash: HashFn) -> None:
    _plant(lab_copy, CAM, b"cam angle;height\n0;45\n", tree_hash)
    with pytest.raises(InputError, match="xlsx") as ei:
        load_lab(lab_copy)
    _check(ei, "cam_high.xlsx")


def test_cam_missing_file(lab_copy: Path, tree_hash: HashFn) -> None:
    (lab_copy / CAM).unlink()
    with pytest.raises(InputError, match="cam sheet not found") as ei:
        load_lab(lab_copy)
    _check(ei, "tests.csv", line=12, column="cam_sheet")
    with pytest.raises(InputError, match="not found") as ei:
        load_cam(lab_copy / CAM)
    _check(ei, "cam_high.xlsx")


def test_cam_direct_construction_validates() -> None:
    with pytest.raises(InputError, match="increasing"):
        Cam("c", 1.0, 1.0, np.array([0.0, 1.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    c = Cam("c", 1.0, 1.0, np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 2.0]))
    with pytest.raises(InputError, match="never descends"):
        c.contact_time_s(0.5, 1.0)


# ---------------------------------------------------------------------------------------
# property tests
# ---------------------------------------------------------------------------------------

_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(min_value=2, max_value=40),
    data=st.data(),
)
def test_trace_parser_round_trip(n: int, data: st.DataObject) -> None:
    lab_m = load_machine(bundled_lab_path() / "machine.toml")
    steps = data.draw(st.lists(st.floats(1e-4, 1.0), min_size=n, max_size=n))
    t = np.cumsum(np.round(steps, 4))
    cols = {
        "time [s]": t,
        "ref vertical position [mm]": None,
        "ref vertical speed [count/s]": None,
        "ref iq vertical [A]": None,
        "vertical position [mm]": None,
        "vertical speed [mm/s]": None,
        "vertical torque [Nm]": None,
        "ref rotational speed [count/s]": None,
        "ref iq rotational [A]": None,
        "rotational torque [Nm]": None,
        "rotational speed [rpm]": None,
        "rotational angle [deg]": None,
    }
    for k in cols:
        if cols[k] is None:
            cols[k] = np.array(data.draw(st.lists(_finite, min_size=n, max_size=n)))
    cols["ref rotational speed [count/s]"][n // 2] = 1000.0  # rotation starts
    order = data.draw(st.permutations(list(cols)))
    df = pd.DataFrame({k: cols[k] for k in order})
    text = f"# test: 3\n# sample_period_s: {float(np.median(np.diff(t)))!r}\n"
    text += df.to_csv(index=False, float_format="%.17g")
    tr = parse_trace(text.encode(), lab_m, path="runs/test_03.csv")
    assert tr.test == 3
    f = tr.frame
    np.testing.assert_allclose(f["time_s"], t, rtol=1e-12)
    np.testing.assert_allclose(f["height_m"], cols["vertical position [mm]"] * 1e-3, rtol=1e-12)
    np.testing.assert_allclose(
        f["rot_angle_rad"], np.deg2rad(cols["rotational angle [deg]"]), rtol=1e-12
    )
    np.testing.assert_allclose(
        f["rot_speed_rad_s"], cols["rotational speed [rpm]"] * np.pi / 30, rtol=1e-12
    )
    np.testing.assert_allclose(
        f["ref_rot_speed_rad_s"],
        cols["ref rotational speed [count/s]"] * 2 * np.pi / 1048576,
        rtol=1e-12,
    )
    np.testing.assert_allclose(
        f["ref_vert_speed_m_s"],
        cols["ref vertical speed [count/s]"] * 0.010 / 1048576,
        rtol=1e-12,
    )


@settings(max_examples=40, deadline=None)
@given(
    onset_idx=st.integers(min_value=20, max_value=150),
    step=st.floats(min_value=0.05, max_value=0.5),
    slope=st.floats(min_value=0.0, max_value=0.5),
    n=st.integers(min_value=200, max_value=600),
    seed=st.integers(0, 2**31),
)
def test_tester_parser_round_trip(
    onset_idx: int, step: float, slope: float, n: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    ang = np.arange(n) * 0.5
    u = np.clip(ang - ang[onset_idx], 0, None)
    tq = np.where(ang >= ang[onset_idx], step + slope * np.deg2rad(u), 0.0)
    tq = np.round(tq + rng.normal(0, 0.003, n), 3)
    lines = ["TORQUE TESTER TT-200  s/n 1", "Sample: Z   Speed: 6 rpm   Axial load: 0,01 kN"]
    lines.append("Angle[deg];Torque[Nm]")
    lines += [f"{a:.1f};{x:.3f}".replace(".", ",") for a, x in zip(ang, tq, strict=True)]
    data = ("\r\n".join(lines) + "\r\n").encode("latin-1")
    c = parse_tester_curve(data, path="torque_char/sample_Z.txt")
    assert c.sample == "Z"
    np.testing.assert_allclose(c.angle_rad, np.deg2rad(ang), rtol=1e-12)
    np.testing.assert_allclose(c.torque_Nm, tq, rtol=1e-12, atol=1e-15)
    assert c.axial_load_N == pytest.approx(10.0)
    # the onset (a step between two samples) is found within one sample
    assert abs(c.onset_rad - np.deg2rad(ang[onset_idx] - 0.25)) <= np.deg2rad(0.5)


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=400))
def test_garbage_bytes_always_input_error(data: bytes) -> None:
    m = load_machine(bundled_lab_path() / "machine.toml")
    for fn in (
        lambda: parse_trace(data, m, path="runs/test_01.csv"),
        lambda: parse_tester_curve(data, path="torque_char/sample_A.txt"),
    ):
        with pytest.raises(InputError):
            fn()
    with tempfile.TemporaryDirectory() as d:
        for name, loader in (
            ("machine.toml", load_machine),
            ("tests.csv", load_test_plan),
            ("reopen.csv", load_reopen),
            ("cam.xlsx", load_cam),
            ("sample_A.txt", load_tester_curve),
        ):
            p = Path(d) / name
            p.write_bytes(data)
            with pytest.raises(InputError) as ei:
                loader(p)
            assert name in str(ei.value)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.text(alphabet='0123456789.,-eE+naif#; \t"x', max_size=30), min_size=1, max_size=12)
)
def test_garbage_text_rows_input_error(rows: list[str]) -> None:
    m = load_machine(bundled_lab_path() / "machine.toml")
    head = (bundled_lab_path() / "runs" / "test_01.csv").read_text().split("\n")[:5]
    text = "\n".join(head + rows) + "\n"
    try:
        tr = parse_trace(text.encode(), m, path="runs/test_01.csv")
    except InputError as e:
        assert "test_01.csv" in str(e)
    else:  # the garbage happened to form valid rows
        assert np.isfinite(tr.frame.to_numpy()).all()
