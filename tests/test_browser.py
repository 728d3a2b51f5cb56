"""The studies and reports in a real browser (Debian's ``chromium``, headless; ``.ci/run``
installs it when it is missing).

One small fit (6 trials, with the validation, so it has the before/after table and the
plots) and one tiny sweep (6 recipes x 2 draws) are stored in a fresh SQLite storage. Then
``capper-tune dashboard`` serves them on 127.0.0.1 and Chromium renders its pages:

- each study's page names its objectives (no "Objective 0");
- each study's note page shows the note's tables;
- the trial that carries the plots shows them, and each image URL answers 200 with an
  image content type and decodes as a PNG;
- each ``report.html`` has its images embedded, they decode, and Chromium shows every one
  of them (``naturalWidth > 0``).
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import matplotlib.image as mpimg
import optuna
import pytest
from capper_tune.cli import main
from capper_tune.identify.fit import FIT_METRIC
from capper_tune.publish import trial_artifact_urls

pytestmark = pytest.mark.slow

TINY_SPEC = """
name = "tiny"
[twin]
test = 6
diagnose_report = ""
[sampling]
sampler = "sobol"
recipes = 6
samples = 2
seed = 3
batch_runs = 12
[params]
head_speed_rpm = { low = 250.0, high = 450.0 }
closure_speed_rpm = { low = 40.0, high = 100.0 }
slowing_torque_Nm = { low = 0.4, high = 0.9 }
current_limit_rot_A = { low = 1.8, high = 2.3 }
rotation_start_cam_deg = 45.0
[objectives]
torque_window_Nm = [1.7, 2.0]
minimize = ["torque_error_Nm", "cycle_time_s", "angle_spread_deg"]
"""


def _chromium() -> str:
    exe = shutil.which("chromium")
    assert exe, "Debian's chromium is needed for this test (apt-get install chromium; .ci/run installs it)"
    return exe


def _render(url: str, profile: Path) -> str:
    """The DOM of ``url`` after Chromium has run its scripts (a fresh profile each time)."""
    cmd = [_chromium(), "--headless", "--disable-gpu", f"--user-data-dir={profile}", "--virtual-time-budget=20000", "--dump-dom", url]
    if os.geteuid() == 0:
        cmd.insert(2, "--no-sandbox")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def _is_png(data: bytes) -> tuple[int, ...]:
    return mpimg.imread(io.BytesIO(data), format="png").shape


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    root = tmp_path_factory.mktemp("browser")
    cwd = os.getcwd()
    os.chdir(root)
    try:
        url = f"sqlite:///{root}/studies/capper.db"
        assert main(["fit", "--test", "6", "--trials", "6", "--storage", url, "--report", "out/fit/report.json", "--plots", "out/fit/plots"]) == 0
        (root / "tiny.toml").write_text(TINY_SPEC)
        assert main(["sweep", "--spec", "tiny.toml", "--storage", url, "--report", "out/sweep/report.json", "--plots", "out/sweep/plots"]) == 0
    finally:
        os.chdir(cwd)
    return root, url


@pytest.fixture(scope="module")
def dashboard(stored):
    root, url = stored
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = "import sys; from capper_tune.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "dashboard", "--storage", url, "--port", str(port)], cwd=root,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        studies = None
        while studies is None:
            assert proc.poll() is None and time.monotonic() < deadline, "the dashboard never answered"
            try:
                with urllib.request.urlopen(f"{base}/api/studies", timeout=2) as r:
                    studies = {s["study_name"]: s["study_id"] for s in json.loads(r.read())["study_summaries"]}
            except OSError:
                time.sleep(0.3)
        yield base, studies
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "dashboard stopped" in out, out
        assert f"artifacts (plots attached to the studies) from {root / 'studies' / 'artifacts'}" in out, out


def _check_artifacts(base: str, url: str, name: str, dom: str, expect: set[str]) -> None:
    """The trial page shows the plots; each image URL loads as a PNG."""
    st = optuna.load_study(study_name=name, storage=url)
    ours = trial_artifact_urls(st)
    imgs = dict(re.findall(r'<img[^>]*alt="([^"]+)"[^>]*src="(/artifacts/[0-9a-f/-]+)"', dom))
    assert expect <= set(imgs), imgs
    assert set(imgs.values()) <= set(ours)
    for alt in expect:
        with urllib.request.urlopen(base + imgs[alt], timeout=30) as r:
            assert r.status == 200
            assert r.headers["Content-Type"] == "image/png"
            shape = _is_png(r.read())
        assert len(shape) == 3 and shape[0] > 100 and shape[1] > 100


def test_fit_study_in_the_browser(stored, dashboard, tmp_path):
    root, url = stored
    base, studies = dashboard
    sid = studies["fit-test-6"]
    dom = _render(f"{base}/dashboard/studies/{sid}", tmp_path / "p1")
    assert FIT_METRIC in dom and "Objective 0" not in dom
    note = _render(f"{base}/dashboard/studies/{sid}/note", tmp_path / "p2")
    assert "<th>parameter</th><th>fitted</th><th>nominal</th>" in note
    assert "<td>slowing_torque_Nm</td>" in note and "<th>mean |error|</th><th>low before</th>" in note
    best = optuna.load_study(study_name="fit-test-6", storage=url).best_trial.number
    trial_dom = _render(f"{base}/dashboard/studies/{sid}/trials?numbers={best}", tmp_path / "p3")
    _check_artifacts(base, url, "fit-test-6", trial_dom, {"overlay_test_06.png", "error_table.png", "trials.png"})


def test_sweep_study_in_the_browser(stored, dashboard, tmp_path):
    root, url = stored
    base, studies = dashboard
    sid = studies["sweep-tiny"]
    dom = _render(f"{base}/dashboard/studies/{sid}", tmp_path / "p1")
    for o in ("torque_error_Nm", "cycle_time_s", "angle_spread_deg"):
        assert o in dom
    assert "Objective 0" not in dom
    note = _render(f"{base}/dashboard/studies/{sid}/note", tmp_path / "p2")
    rep = json.loads((root / "out" / "sweep" / "report.json").read_text())
    assert "robust best recipe" in note
    if rep["robust_best"]["count"]:
        assert f"is recipe {rep['robust_best']['recipes'][0]['recipe']} (trial" in note and "<td>head_speed_rpm</td>" in note
    else:
        assert rep["robust_best"]["message"] in note
    assert "<th>recipe</th><th>trial</th><th>torque_error_Nm</th>" in note  # the front's table
    from capper_tune.sweep.notes import showcase_trial

    sst = optuna.load_study(study_name="sweep-tiny", storage=url)
    t = showcase_trial(sst, rep)
    assert t is not None and t.number in {b.number for b in sst.best_trials}  # a best trial of the front
    trial_dom = _render(f"{base}/dashboard/studies/{sid}/trials?numbers={t.number}", tmp_path / "p3")
    _check_artifacts(base, url, "sweep-tiny", trial_dom, {"pareto.png"})


@pytest.mark.parametrize("job", ["fit", "sweep"])
def test_report_html_shows_every_image(stored, tmp_path, job):
    root, _ = stored
    page = root / "out" / job / "report.html"
    html = page.read_text()
    pngs = sorted((root / "out" / job / "plots").glob("*.png"))
    embedded = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert len(embedded) == len(pngs) >= 2
    for data in embedded:
        assert len(_is_png(base64.b64decode(data))) == 3
    assert "<table>" in html and "/artifacts/" not in html and "src=\"http" not in html  # self-contained
    # Chromium counts the images it decoded; the page itself has no script
    probe = tmp_path / "probe.html"
    probe.write_text(html.replace("</body>", "<script>window.addEventListener('load', () => document.body.setAttribute("
                                  "'data-shown', [...document.images].filter(i => i.complete && i.naturalWidth > 0).length));"
                                  "</script></body>"))
    dom = _render(probe.as_uri(), tmp_path / "p")
    m = re.search(r'data-shown="(\d+)"', dom)
    assert m and int(m.group(1)) == len(pngs)
