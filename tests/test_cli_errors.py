"""The CLI's error contract on a corpus of malformed lab folders.

Every case plants one defect in a copy of the bundled lab data and runs the real CLI
(``main([...])`` in-process, a few as subprocesses). Each must exit 2 with a single line on
stderr that names the culprit file and, where there is one, the line, column, key or cell,
and must leave every file of the data folder byte-identical. A diverging simulation exits
3 naming the time and the signal. The loaders' own unit and property tests are in
``test_lab.py``; this file is about what a user sees at the command line.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import openpyxl
import pandas as pd
import pytest
from capper_tune.cli import main
from capper_tune.io.campaign import bundled_lab_path

HashFn = Callable[[Path], dict[str, str]]
Mutator = Callable[[Path], list[str]]

RUN = "runs/test_06.csv"  # the reference test's trace: `fit --test 6` loads it
HEADER_LINE = 4  # three metadata lines, then the channel header
TT = "torque_char/sample_C.txt"
CAM = "cam/cam_low.xlsx"  # the sheet test 6 runs
TOML = "machine.toml"
PLAN = "tests.csv"
NL = b"\n"


# ----- planting helpers -------------------------------------------------------------------


def _text_lines(p: Path) -> list[str]:
    return p.read_bytes().decode("latin-1").split("\n")


def _put_lines(p: Path, lines: list[str]) -> None:
    p.write_bytes("\n".join(lines).encode("latin-1"))


def _replace_once(p: Path, old: str, new: str) -> None:
    text = p.read_text(encoding="latin-1")
    assert text.count(old) >= 1, f"{old!r} not in {p.name}"
    p.write_text(text.replace(old, new, 1), encoding="latin-1")


def _set_trace_field(root: Path, line: int, field: int, value: str) -> list[str]:
    p = root / RUN
    lines = _text_lines(p)
    parts = lines[line - 1].split(",")
    parts[field] = value
    lines[line - 1] = ",".join(parts)
    _put_lines(p, lines)
    column = _text_lines(p)[HEADER_LINE - 1].split(",")[field]
    return ["test_06.csv", f"line {line}", repr(column)]


def _edit_trace_rows(root: Path, edit: Callable[[list[str]], list[str]]) -> None:
    """Apply ``edit`` to the comma-split header and every data row of the trace."""
    p = root / RUN
    lines = _text_lines(p)
    for i in range(HEADER_LINE - 1, len(lines)):
        if lines[i]:
            lines[i] = ",".join(edit(lines[i].split(",")))
    _put_lines(p, lines)


def _edit_cam(root: Path, edit: Callable[[openpyxl.worksheet.worksheet.Worksheet], None]) -> None:
    p = root / CAM
    wb = openpyxl.load_workbook(p)
    edit(wb.worksheets[0])
    buf = io.BytesIO()
    wb.save(buf)
    p.write_bytes(buf.getvalue())


def _plan_line(root: Path, line: int, new: str) -> None:
    p = root / PLAN
    lines = _text_lines(p)
    lines[line - 1] = new
    _put_lines(p, lines)


# ----- the corpus: one defect each --------------------------------------------------------
# A mutator plants the defect and returns the fragments the one-line message must contain.


def trace_truncated_mid_line(root: Path) -> list[str]:
    p = root / RUN
    data = p.read_bytes()
    cut = data.rfind(b",", 0, len(data) - 2) - 2  # the file ends inside a row
    p.write_bytes(data[:cut])
    return ["test_06.csv", f"line {data[:cut].count(NL) + 1}", "truncated"]


def trace_column_missing(root: Path) -> list[str]:
    _edit_trace_rows(root, lambda parts: parts[:10] + parts[11:])  # drop rotational speed
    return ["test_06.csv", f"line {HEADER_LINE}", "rotational speed", "missing"]


def trace_column_renamed(root: Path) -> list[str]:
    _replace_once(root / RUN, "rotational angle [deg]", "rot angle [deg]")
    return ["test_06.csv", f"line {HEADER_LINE}", "rotational angle", "missing"]


def trace_nan(root: Path) -> list[str]:
    return _set_trace_field(root, 321, 9, "nan") + ["not a finite number"]


def trace_inf(root: Path) -> list[str]:
    return _set_trace_field(root, 800, 4, "inf") + ["not a finite number"]


def trace_text_in_number(root: Path) -> list[str]:
    return _set_trace_field(root, 1200, 5, "abc") + ["not a number: 'abc'"]


def trace_time_not_increasing(root: Path) -> list[str]:
    prev = _text_lines(root / RUN)[998].split(",")[0]
    return _set_trace_field(root, 1000, 0, prev) + ["time not strictly increasing"]


def trace_empty_file(root: Path) -> list[str]:
    (root / RUN).write_bytes(b"")
    return ["test_06.csv", "empty file"]


def trace_header_without_rows(root: Path) -> list[str]:
    _put_lines(root / RUN, _text_lines(root / RUN)[:HEADER_LINE] + [""])
    return ["test_06.csv", f"line {HEADER_LINE}", "without data rows"]


def trace_binary_garbage(root: Path) -> list[str]:
    p = root / RUN
    data = p.read_bytes()
    rng = np.random.default_rng(11)
    pos = data.index(b"\n0.500,") + 1
    p.write_bytes(data[:pos] + b"\xff\xfe\x00" + bytes(rng.integers(0, 256, 64, dtype=np.uint8)) + data[pos:])
    return ["test_06.csv", f"line {data[:pos].count(NL) + 1}"]


def trace_rotation_never_starts(root: Path) -> list[str]:
    def zero_ref(parts: list[str]) -> list[str]:
        if not parts[0].startswith("time"):
            parts[7] = "0"
        return parts

    _edit_trace_rows(root, zero_ref)
    return ["test_06.csv", "rotation never starts", "'ref rotational speed [count/s]'"]


def trace_missing_file(root: Path) -> list[str]:
    (root / RUN).unlink()
    return ["test_06.csv", "not found"]


def torque_tester_header_only(root: Path) -> list[str]:
    p = root / TT
    p.write_bytes(b"\r\n".join(p.read_bytes().split(b"\r\n")[:3]) + b"\r\n")
    return ["sample_C.txt", "line 3", "no data rows"]


def torque_tester_torque_never_rises(root: Path) -> list[str]:
    p = root / TT
    rng = np.random.default_rng(3)
    lines = p.read_bytes().decode("latin-1").split("\r\n")
    out = lines[:3] + [
        f"{ln.split(';')[0]};{rng.normal(0, 0.004):.3f}".replace(".", ",") for ln in lines[3:] if ln
    ]
    p.write_bytes(("\r\n".join(out) + "\r\n").encode("latin-1"))
    return ["sample_C.txt", "never rises above the noise"]


def torque_tester_garbage_line(root: Path) -> list[str]:
    p = root / TT
    lines = p.read_bytes().decode("latin-1").split("\r\n")
    lines[29] = "@@ ERROR 17 @@"
    p.write_bytes("\r\n".join(lines).encode("latin-1"))
    return ["sample_C.txt", "line 30", "garbage line"]


def cam_speed_cell_missing(root: Path) -> list[str]:
    _edit_cam(root, lambda ws: ws.__setitem__("B2", None))
    return ["cam_low.xlsx", "cell B2", "missing"]


def cam_heights_as_text(root: Path) -> list[str]:
    def as_text(ws: openpyxl.worksheet.worksheet.Worksheet) -> None:
        for r in range(6, ws.max_row + 1):
            v = ws[f"B{r}"].value
            if v is not None:
                ws[f"B{r}"] = str(v)

    _edit_cam(root, as_text)
    return ["cam_low.xlsx", "cell B6", "text"]


def cam_not_xlsx(root: Path) -> list[str]:
    (root / CAM).write_bytes(b"cam angle;height\n0;45\n")
    return ["cam_low.xlsx", "xlsx"]


def cam_missing_from_folder(root: Path) -> list[str]:
    (root / CAM).unlink()
    return ["cam_low.xlsx", "tests.csv", "line 2", "'cam_sheet'", "not found"]


def toml_negative_inertia(root: Path) -> list[str]:
    _replace_once(root / TOML, "rotor_inertia_kgm2 = 0.00011", "rotor_inertia_kgm2 = -0.00011")
    return ["machine.toml", "key 'rotational.motor.rotor_inertia_kgm2'", "positive"]


def toml_unknown_key(root: Path) -> list[str]:
    _replace_once(root / TOML, "dc_bus_V = 560.0\n", "dc_bus_V = 560.0\nbus_ripple_V = 3.0\n")
    return ["machine.toml", "key 'drive.bus_ripple_V'", "unknown key"]


def toml_misspelt_key(root: Path) -> list[str]:
    _replace_once(root / TOML, "pole_pairs = 5", "pole_pairz = 5")
    return ["machine.toml", "key 'rotational.motor.pole_pairz'", "did you mean 'pole_pairs'"]


def toml_missing_key(root: Path) -> list[str]:
    _replace_once(root / TOML, "moving_mass_kg = 7.6\n", "")
    return ["machine.toml", "key 'vertical.mechanics.moving_mass_kg'", "missing key"]


def toml_syntax_error(root: Path) -> list[str]:
    _replace_once(root / TOML, "[drive]", "[drive")
    return ["machine.toml", "line 32", "column 7", "syntax"]


def toml_zero_inductance(root: Path) -> list[str]:
    _replace_once(root / TOML, "inductance_d_H = 0.03\n", "inductance_d_H = 0.0\n")
    return ["machine.toml", "key 'rotational.motor.inductance_d_H'", "positive"]


def toml_missing_file(root: Path) -> list[str]:
    (root / TOML).unlink()
    return ["machine.toml", "missing"]


def plan_duplicate_test(root: Path) -> list[str]:
    _plan_line(root, 7, "5,low,P06,cam_low.xlsx,180,10,60,0.6,45,2.1")
    return ["tests.csv", "line 7", "column 'test'", "duplicate test"]


def plan_not_a_number(root: Path) -> list[str]:
    _plan_line(root, 7, "6,low,P06,cam_low.xlsx,fast,10,60,0.6,45,2.1")
    return ["tests.csv", "line 7", "column 'cam_speed_deg_s'", "not a number"]


def plan_negative_value(root: Path) -> list[str]:
    _plan_line(root, 7, "6,low,P06,cam_low.xlsx,180,10,-60,0.6,45,2.1")
    return ["tests.csv", "line 7", "column 'closure_speed_rpm'", "positive"]


def plan_missing_file(root: Path) -> list[str]:
    (root / PLAN).unlink()
    return ["tests.csv", "missing"]


def plan_missing_column(root: Path) -> list[str]:
    df = pd.read_csv(root / PLAN).drop(columns=["slowing_torque_Nm"])
    (root / PLAN).write_text(df.to_csv(index=False))
    return ["tests.csv", "line 1", "column 'slowing_torque_Nm'", "missing column"]


def plan_test_absent(root: Path) -> list[str]:
    lines = _text_lines(root / PLAN)
    _put_lines(root / PLAN, [ln for ln in lines if not ln.startswith("6,")])
    return ["tests.csv", "test 6 is not in the test plan"]


@dataclass(frozen=True)
class Case:
    mutate: Mutator
    commands: tuple[str, ...]


FIT, SIM = ("fit",), ("simulate",)
BOTH = ("simulate", "fit")
CORPUS: list[Case] = [
    Case(trace_truncated_mid_line, FIT),
    Case(trace_column_missing, FIT),
    Case(trace_column_renamed, FIT),
    Case(trace_nan, FIT),
    Case(trace_inf, FIT),
    Case(trace_text_in_number, FIT),
    Case(trace_time_not_increasing, FIT),
    Case(trace_empty_file, FIT),
    Case(trace_header_without_rows, FIT),
    Case(trace_binary_garbage, FIT),
    Case(trace_rotation_never_starts, FIT),
    Case(trace_missing_file, FIT),
    Case(torque_tester_header_only, BOTH),
    Case(torque_tester_torque_never_rises, SIM),
    Case(torque_tester_garbage_line, SIM),
    Case(cam_speed_cell_missing, BOTH),
    Case(cam_heights_as_text, SIM),
    Case(cam_not_xlsx, SIM),
    Case(cam_missing_from_folder, SIM),
    Case(toml_negative_inertia, SIM),
    Case(toml_unknown_key, SIM),
    Case(toml_misspelt_key, BOTH),
    Case(toml_missing_key, SIM),
    Case(toml_syntax_error, SIM),
    Case(toml_zero_inductance, SIM),
    Case(toml_missing_file, SIM),
    Case(plan_duplicate_test, SIM),
    Case(plan_not_a_number, BOTH),
    Case(plan_negative_value, SIM),
    Case(plan_missing_file, SIM),
    Case(plan_missing_column, SIM),
    Case(plan_test_absent, BOTH),
]

PARAMS = [
    pytest.param(c.mutate, cmd, id=f"{c.mutate.__name__}-{cmd}") for c in CORPUS for cmd in c.commands
]


def _argv(cmd: str, data: Path) -> list[str]:
    if cmd == "fit":
        return ["fit", "--data", str(data), "--trials", "2", "--no-validate"]
    return ["simulate", "--data", str(data), "--test", "6"]


def test_corpus_is_large_enough() -> None:
    assert len(CORPUS) >= 30
    assert len({c.mutate.__name__ for c in CORPUS}) == len(CORPUS)


@pytest.mark.parametrize(("mutate", "cmd"), PARAMS)
def test_malformed_input_exits_2_naming_the_culprit(
    mutate: Mutator,
    cmd: str,
    lab_copy: Path,
    tree_hash: HashFn,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    expected = mutate(lab_copy)
    before = tree_hash(lab_copy)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    rc = main(_argv(cmd, lab_copy))
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("capper-tune: error: "), err
    for frag in expected:
        assert frag in lines[0], f"{frag!r} not in {lines[0]!r}"
    assert "Traceback" not in err
    assert tree_hash(lab_copy) == before  # nothing written, nothing changed, nothing added


def test_bundled_lab_is_valid_for_both_commands(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The control: the unplanted data passes, so each corpus failure is its defect's."""
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--test", "6"]) == 0
    assert main(["fit", "--trials", "2", "--no-validate"]) == 0
    assert "error" not in capsys.readouterr().err.lower()


# ----- simulation failure: exit 3 naming the time and the signal -------------------------


def write_config(path: Path, lab: Path, model: str = "") -> Path:
    """A machine config TOML: the lab's data sheet plus [model], [recipe] and [cap] tables,
    with the cam sheet and tester folder given relative to the config file."""
    rel = os.path.relpath(lab, path.parent)
    path.write_text(
        (lab / TOML).read_text()
        + f"\n[model]\n{model}\n"
        + f'\n[recipe]\ncam_sheet = "{rel}/cam/cam_low.xlsx"\n'
        + f'\n[cap]\ntester_dir = "{rel}/torque_char"\n'
    )
    return path


DIVERGING = "gravity_m_s2 = 1e4\nt_end_s = 0.5\n"  # a load the vertical motor cannot hold
SIM_FAILURE = re.compile(r"^capper-tune: simulation failed: .*t = \d+\.\d+ s.* signal '\w+'")


def test_diverging_simulation_exits_3_naming_time_and_signal(
    lab_copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = write_config(tmp_path / "diverge.toml", lab_copy, DIVERGING)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--config", str(cfg)]) == 3
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and SIM_FAILURE.match(lines[0]), lines
    # The same config without the defect runs: the failure is the divergence's.
    ok = write_config(tmp_path / "ok.toml", lab_copy)
    assert main(["simulate", "--config", str(ok)]) == 0


# ----- real subprocesses: no traceback unless --debug, exit codes as documented -----------


def _capper_tune() -> str:
    exe = Path(sys.executable).with_name("capper-tune")
    assert exe.is_file(), f"console script not installed next to {sys.executable}"
    return str(exe)


def test_subprocesses_exit_codes_and_stderr(lab_copy: Path, tmp_path: Path, tree_hash: HashFn) -> None:
    """Real processes, at once: two input errors (exit 2, one line, no traceback) and a
    closed stdout pipe (exit 141, nothing on stderr)."""
    exe = _capper_tune()
    want_trace = trace_text_in_number(lab_copy)
    bad_toml = tmp_path / "lab_toml"
    shutil.copytree(bundled_lab_path(), bad_toml)
    want_toml = toml_syntax_error(bad_toml)
    hashes = {d: tree_hash(d) for d in (lab_copy, bad_toml)}
    runs = {
        "fit-trace": [exe, "fit", "--data", str(lab_copy), "--trials", "2", "--no-validate"],
        "simulate-toml": [exe, "simulate", "--data", str(bad_toml), "--test", "6"],
        "pipe": [exe, "simulate", "--test", "6"],
    }
    procs = {
        k: subprocess.Popen(argv, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for k, argv in runs.items()
    }
    procs["pipe"].stdout.close()  # the reader went away before the first line was written
    res = {}
    for k, p in procs.items():
        err = p.stderr.read()
        if k != "pipe":
            p.stdout.read()
        res[k] = (p.wait(timeout=180), err)
    for k, want in (("fit-trace", want_trace), ("simulate-toml", want_toml)):
        rc, err = res[k]
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and "Traceback" not in err, (k, rc, err)
        assert all(f in lines[0] for f in want), (k, want, lines[0])
    rc, err = res["pipe"]
    assert rc == 141 and err == "", (rc, err)
    assert {d: tree_hash(d) for d in hashes} == hashes


def test_debug_shows_the_traceback(
    lab_copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    want = toml_syntax_error(lab_copy)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--data", str(lab_copy), "--test", "6", "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert all(f in err.strip().splitlines()[-1] for f in want), err


# ----- argument and path errors -----------------------------------------------------------


ARG_ERRORS = {
    "jobs-0": (["fit", "--jobs", "0", "--trials", "2", "--no-validate"], ["key '--jobs'", ">= 1"]),
    "trials-0": (["fit", "--trials", "0", "--no-validate"], ["key '--trials'"]),
    "storage-not-a-url": (["fit", "--trials", "2", "--no-validate", "--storage", "nowhere"],
                          ["key '--storage'"]),
    "storage-dir-impossible": (["fit", "--trials", "2", "--no-validate",
                                "--storage", "sqlite:////proc/capper/x.db"], ["/proc/capper"]),
    "out-dir-impossible": (["simulate", "--test", "6", "--out", "/proc/capper/x.csv"],
                           ["/proc/capper"]),
    "out-suffix": (["simulate", "--test", "6", "--out", "trace.txt"], ["trace.txt", "key '--out'"]),
    "plot-suffix": (["simulate", "--test", "6", "--plot", "plot.txt"], ["plot.txt", "key '--plot'"]),
    "data-missing": (["simulate", "--data", "no_such_dir", "--test", "6"], ["no_such_dir", "not found"]),
    "test-absent": (["simulate", "--test", "99"], ["tests.csv", "test 99"]),
    "test-not-int": (["simulate", "--test", "six"], ["--test", "invalid int value"]),
    "no-test": (["simulate"], ["key '--test'"]),
    "no-such-command": (["fly"], ["invalid choice: 'fly'"]),
}


@pytest.mark.parametrize(("argv", "fragments"), list(ARG_ERRORS.values()), ids=list(ARG_ERRORS))
def test_argument_errors_exit_2(
    argv: list[str],
    fragments: list[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("capper-tune: error: "), lines
    assert all(f in lines[0] for f in fragments), (fragments, lines[0])
