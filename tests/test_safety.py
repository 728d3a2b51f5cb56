"""Safety: configs are data, outputs never land on inputs, the dashboard stays on loopback,
study names cannot escape.

- A config is TOML read as data: a Python expression in a numeric key is a string and is
  refused naming the key (exit 2); a pickle handed over as a config is refused unread.
- ``--out``, ``--summary``, ``--plot``, ``--report`` and ``--plots`` pointing into the data
  folder (directly, through a symlink, or onto a file a config reads) exit 2 and leave the
  folder byte-identical.
- ``capper-tune dashboard`` listens on 127.0.0.1 unless told otherwise.
- ``--study ../x``, ``a/b``, ``/etc/passwd`` and the like exit 2 before anything is written.
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import optuna
import pytest
from capper_tune.cli import build_parser, main
from capper_tune.io.campaign import bundled_lab_path

HashFn = Callable[[Path], dict[str, str]]


def _config(path: Path, lab: Path, extra: dict[str, str] | None = None) -> Path:
    """A config TOML: the lab's data sheet plus [model], [recipe] and [cap], the cam sheet and
    the tester folder relative to the config; ``extra`` adds raw lines to a table."""
    extra = extra or {}
    rel = os.path.relpath(lab, path.parent)
    path.write_text(
        (lab / "machine.toml").read_text()
        + f"\n[model]\n{extra.get('model', '')}\n"
        + f'\n[recipe]\ncam_sheet = "{rel}/cam/cam_low.xlsx"\n{extra.get("recipe", "")}\n'
        + f'\n[cap]\ntester_dir = "{rel}/torque_char"\n{extra.get("cap", "")}\n'
    )
    return path


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("capper-tune: error: "), lines
    return lines[0]


# ----- configs are data -------------------------------------------------------------------

MARKER = "capper_tune_was_here"


@pytest.mark.parametrize(
    ("table", "line", "key"),
    [
        ("model", f"gravity_m_s2 = \"__import__('os').system('touch {MARKER}')\"",
         "model.gravity_m_s2"),
        ("recipe", 'cam_speed_deg_s = "180 * 2"', "recipe.cam_speed_deg_s"),
        ("cap", 'alpha = "eval(\'1.2\')"', "cap.alpha"),
    ],
)
def test_expression_in_a_numeric_key_is_refused(
    table: str, line: str, key: str, lab_copy: Path, tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    cfg = _config(tmp_path / "evil.toml", lab_copy, {table: line})
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--config", str(cfg)]) == 2
    msg = _one_error_line(capsys)
    assert "evil.toml" in msg and f"key {key!r}" in msg, msg
    assert not (tmp_path / MARKER).exists()


def test_the_config_without_the_expression_runs(
    lab_copy: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The control of the test above: its configs fail because of the expression alone."""
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "--config", str(_config(tmp_path / "ok.toml", lab_copy))]) == 0


class _Payload:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {MARKER}",))


def test_a_pickle_is_not_a_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "config.toml"
    cfg.write_bytes(pickle.dumps(_Payload()))
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--config", str(cfg)]) == 2
    assert "config.toml" in _one_error_line(capsys)
    assert not (tmp_path / MARKER).exists()


# ----- outputs never overwrite inputs -----------------------------------------------------


@pytest.mark.parametrize(
    ("cmd", "flag", "target"),
    [
        ("simulate", "--out", "runs/test_06.csv"),
        ("simulate", "--out", "new_trace.parquet"),
        ("simulate", "--summary", "machine.toml"),
        ("simulate", "--plot", "cam/plot.png"),
        ("fit", "--report", "report.json"),
        ("fit", "--plots", "plots"),
        ("fit", "--plots", "."),
    ],
)
def test_outputs_into_the_data_folder_are_refused(
    cmd: str, flag: str, target: str, lab_copy: Path, tmp_path: Path, tree_hash: HashFn,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    before = tree_hash(lab_copy)
    monkeypatch.chdir(tmp_path)
    argv = [cmd, "--data", str(lab_copy), flag, str(lab_copy / target)]
    argv += ["--test", "6"] + (["--trials", "2", "--no-validate"] if cmd == "fit" else [])
    capsys.readouterr()
    assert main(argv) == 2
    msg = _one_error_line(capsys)
    assert f"key {flag!r}" in msg and "input data folder" in msg, msg
    assert tree_hash(lab_copy) == before
    assert not (tmp_path / "studies").exists()  # refused before any study was opened


def test_output_through_a_symlink_into_the_data_folder_is_refused(
    lab_copy: Path, tmp_path: Path, tree_hash: HashFn,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    (tmp_path / "innocent").symlink_to(lab_copy / "runs")
    before = tree_hash(lab_copy)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--data", str(lab_copy), "--test", "6",
                 "--out", "innocent/test_06.csv"]) == 2
    assert "key '--out'" in _one_error_line(capsys)
    assert tree_hash(lab_copy) == before


def test_output_into_the_bundled_data_is_refused(
    tmp_path: Path, tree_hash: HashFn, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bundled = bundled_lab_path()  # the input when --data is not given
    before = tree_hash(bundled)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--test", "6", "--out", str(bundled / "trace.csv")]) == 2
    assert "key '--out'" in _one_error_line(capsys)
    assert tree_hash(bundled) == before


@pytest.mark.parametrize(
    ("flag", "target"),
    [
        ("--out", "config.csv"),  # the config itself (a config may have any name)
        ("--summary", "lab/cam/cam_low.xlsx"),  # the cam sheet the config reads
        ("--summary", "lab/torque_char/sample_A.txt"),  # a tester export it reads
    ],
)
def test_outputs_onto_a_configs_inputs_are_refused(
    flag: str, target: str, lab_copy: Path, tmp_path: Path, tree_hash: HashFn,
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    cfg = _config(tmp_path / ("config.csv" if target == "config.csv" else "config.toml"), lab_copy)
    cfg_bytes = cfg.read_bytes()
    before = tree_hash(lab_copy)
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["simulate", "--config", str(cfg), flag, target]) == 2
    assert f"key {flag!r}" in _one_error_line(capsys)
    assert tree_hash(lab_copy) == before
    assert cfg.read_bytes() == cfg_bytes


# ----- the dashboard stays on loopback ----------------------------------------------------


def _listening(port: int) -> list[str]:
    """Local addresses (hex, as in /proc/net/tcp{,6}) of sockets listening on ``port``."""
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            for row in f.readlines()[1:]:
                local, state = row.split()[1], row.split()[3]
                addr, p = local.rsplit(":", 1)
                if state == "0A" and int(p, 16) == port:
                    out.append(addr)
    return out


def test_dashboard_defaults_to_loopback(tmp_path: Path) -> None:
    assert build_parser().parse_args(["dashboard"]).host == "127.0.0.1"
    (tmp_path / "studies").mkdir()
    optuna.create_study(storage=f"sqlite:///{tmp_path}/studies/capper.db", study_name="s")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    exe = Path(sys.executable).with_name("capper-tune")
    p = subprocess.Popen([str(exe), "dashboard", "--port", str(port)], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not _listening(port):
            assert p.poll() is None, p.communicate()
            assert time.monotonic() < deadline, "the dashboard never listened"
            time.sleep(0.1)
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, and nothing else
        with socket.create_connection(("127.0.0.1", port), timeout=30) as c:
            c.sendall(b"GET / HTTP/1.0\r\n\r\n")
            reply = b"".join(iter(lambda: c.recv(4096), b""))  # until the server closes
        assert reply.startswith(b"HTTP/1.")
    finally:
        p.send_signal(signal.SIGINT)
        try:
            out, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()
            raise AssertionError("the dashboard did not stop on Ctrl-C") from None
    assert p.returncode == 0, err
    assert f"http://127.0.0.1:{port}/" in out


# ----- study names cannot escape ----------------------------------------------------------


ESCAPES = ["../x", "a/b", "/etc/passwd", "..", "x/../../y", ".x", "a\\b", "~root", "a b"]


@pytest.mark.parametrize(
    ("cmd", "name"),
    [("fit", n) for n in ESCAPES] + [("sweep", n) for n in ESCAPES[:3]],
)
def test_study_names_cannot_escape(
    cmd: str, name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    argv = [cmd, "--study", name] + (["--trials", "2", "--no-validate"] if cmd == "fit" else [])
    assert main(argv) == 2
    assert "key '--study'" in _one_error_line(capsys)
    # no storage, no report, nothing written (sweep leaves its empty output folders)
    assert [q for q in tmp_path.rglob("*") if not q.is_dir()] == []
    if cmd == "fit":
        assert os.listdir(tmp_path) == []
