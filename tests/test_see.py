"""What the engineer sees (issue 15): progress lines off a terminal, metric names and
log10_loss on the studies, notes and artifacts that replace (not pile up), the summary
documents, and a dashboard server that does not swallow Ctrl-C."""

from __future__ import annotations

import io
import json
import math
import threading
import urllib.error
import urllib.request
from pathlib import Path

import optuna
import pytest
import tqdm.std
from capper_tune.cli import main
from capper_tune.identify.fit import FIT_METRIC
from capper_tune.progress import LOG_INTERVAL_S, advance_to, progress_bar
from capper_tune.publish import artifact_dir, publish, trial_artifact_urls
from capper_tune.summary import Doc

# --- progress ---------------------------------------------------------------------------


class _Clock:
    def __init__(self) -> None:
        self.t = 1_000_000.0

    def __call__(self) -> float:
        return self.t


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_off_a_terminal_is_a_line_per_interval(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(tqdm.std, "time", clock)
    out = io.StringIO()
    bar = progress_bar(total=200, desc="job", unit="trial", file=out)
    for i in range(200):  # 200 updates over 100 s
        clock.t += 0.5
        advance_to(bar, i + 1)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    # the first line, one per 10 s (100 s / 10 s), the last line
    assert 3 <= len(lines) <= 2 + int(100 / LOG_INTERVAL_S)
    assert "0/200" in lines[0] and "200/200" in lines[-1]
    assert all(line.startswith("job:") for line in lines)


def test_progress_on_a_terminal_stays_live(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(tqdm.std, "time", clock)
    out = _Tty()
    bar = progress_bar(total=50, desc="job", file=out)
    for i in range(50):
        clock.t += 0.5
        advance_to(bar, i + 1)
    bar.close()
    text = out.getvalue()
    assert text.count("\r") > 20  # redrawn in place, many times


def test_progress_off_terminal_keeps_last_line_of_a_transient_bar():
    out = io.StringIO()
    for _ in progress_bar(range(5), desc="aligning", file=out, leave=False):
        pass
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and "5/5" in lines[-1]


def test_redirected_fit_writes_few_progress_lines(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    url = f"sqlite:///{tmp_path}/s.db"
    assert main(["fit", "--trials", "12", "--storage", url, "--no-validate"]) == 0
    err = capsys.readouterr().err
    bar = [line for line in err.splitlines() if line.startswith("fit fit-test-6:")]
    assert "\r" not in err
    assert 2 <= len(bar) <= 4, err
    st = optuna.load_study(study_name="fit-test-6", storage=url)
    assert st.metric_names == [FIT_METRIC]
    assert FIT_METRIC.startswith("fit loss = (final_angle_error_deg/2)^2")
    done = [t for t in st.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 12
    for t in done:
        assert t.user_attrs["log10_loss"] == pytest.approx(math.log10(t.value), abs=1e-12)
    # --no-validate (a worker of a parallel study) writes a page without plots and leaves the
    # note to the run with the validation: workers finishing together would interleave it
    from optuna_dashboard._note import get_note

    assert get_note(st) == ""
    page = (tmp_path / "out" / "fit-test-6" / "report.html").read_text()
    assert "<td>slowing_torque_Nm</td>" in page and "data:image/png" not in page


# --- notes and artifacts ----------------------------------------------------------------


def _png(path: Path, colour: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.set_facecolor(colour)
    fig.savefig(path)
    plt.close(fig)
    return path


def test_publish_replaces_its_artifacts(tmp_path):
    url = f"sqlite:///{tmp_path}/studies/x.db"
    (tmp_path / "studies").mkdir()
    st = optuna.create_study(storage=url, study_name="s")
    st.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=4)
    art = artifact_dir(url)
    assert art == tmp_path / "studies" / "artifacts"
    plots = [_png(tmp_path / "a.png", "red"), _png(tmp_path / "b.png", "blue")]
    first = publish(st, note="# one\n\n| a | b |\n|---|---|\n| 1 | 2 |", plots=plots, trial=st.trials[1], artifacts=art)
    assert len(first) == 2 and all(u.startswith(f"/artifacts/{st._study_id}/{st.trials[1]._trial_id}/") for u in first)
    second = publish(st, note="# two", plots=plots, trial=st.best_trial, artifacts=art)
    assert trial_artifact_urls(st) == second and set(first).isdisjoint(second)
    assert len(list(art.iterdir())) == 2  # the first upload's files are gone
    sys_attrs = st._storage.get_study_system_attrs(st._study_id)
    live = [json.loads(v) for k, v in sys_attrs.items() if k.startswith("dashboard:artifacts:") and json.loads(v)]
    assert sorted(m["filename"] for m in live) == ["a.png", "b.png"]
    assert all(m["mimetype"] == "image/png" for m in live)
    from optuna_dashboard._note import get_note

    assert get_note(st) == "# two"


def test_the_note_is_saved_without_importing_the_dashboards_app(tmp_path):
    """publish writes the note with the dashboard's own save_note, loaded without the
    package's web app and scikit-learn, and the dashboard reads it back."""
    import subprocess
    import sys
    import textwrap

    url = f"sqlite:///{tmp_path}/n.db"
    code = textwrap.dedent(f"""
        import sys
        import optuna
        from capper_tune.publish import publish
        st = optuna.create_study(storage={url!r}, study_name="n")
        publish(st, note="# n\\n\\nfirst")
        publish(st, note="# n\\n\\nsecond")
        print("optuna_dashboard" in sys.modules, "sklearn" in sys.modules)
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["False", "False"]
    from optuna_dashboard._note import get_note, note_ver_key

    st = optuna.load_study(study_name="n", storage=url)
    assert get_note(st) == "# n\n\nsecond"
    assert st._storage.get_study_system_attrs(st._study_id)[note_ver_key(None)] == 2

def test_artifact_dir_choices(tmp_path):
    assert artifact_dir("sqlite:///studies/capper.db") == Path("studies/artifacts")
    assert artifact_dir(str(tmp_path / "j" / "c.journal")) == tmp_path / "j" / "artifacts"
    assert artifact_dir("postgresql://u@h/db") == Path("studies/artifacts")
    assert artifact_dir("sqlite:///studies/capper.db", str(tmp_path / "elsewhere")) == tmp_path / "elsewhere"


def test_artifacts_flag_reaches_the_dashboard_and_is_refused_inside_the_data(tmp_path, capsys):
    from capper_tune.cli import build_parser
    from capper_tune.dashboard import dashboard_args
    from capper_tune.io.campaign import load_lab

    url = f"sqlite:///{tmp_path}/s.db"
    optuna.create_study(storage=url, study_name="s")
    a = build_parser().parse_args(["dashboard", "--storage", url, "--artifacts", str(tmp_path / "art")])
    assert dashboard_args(a)["artifacts"] == tmp_path / "art"
    assert dashboard_args(build_parser().parse_args(["dashboard", "--storage", url]))["artifacts"] == tmp_path / "artifacts"
    inside = str(load_lab().root / "plots")
    for cmd in (["fit", "--no-validate"], ["diagnose"], ["sweep"]):
        assert main([*cmd, "--storage", url, "--artifacts", inside]) == 2
        err = capsys.readouterr().err
        assert "--artifacts" in err and "input data folder" in err
        assert err.count("\n") == 1


def test_doc_markdown_and_html_tables():
    from capper_tune.report_html import render_html

    d = Doc("t").h("values").table(["name", "value"], [["a|b", 1.23456789], ["n", None]]).p("**bold** `code`")
    md = d.markdown()
    assert "| a\\|b | 1.235 |" in md and "| n | - |" in md and md.startswith("# t\n")
    page = render_html(d)
    assert "<td>a|b</td><td>1.235</td>" in page and "<b>bold</b> <code>code</code>" in page


def test_sweep_doc_names_the_robust_best_recipe():
    from capper_tune.summary import sweep_doc

    rec = {"recipe": 4, "trial": 4, "settings": {"head_speed_rpm": 390.0}, "objectives": {"cycle_time_s": 0.7},
           "closure_torque_Nm": {"mean": 1.8, "std": 0.01}, "cycle_time_s": {"mean": 0.7, "std": 0.0},
           "angle_past_engagement_deg": {"mean": 500.0, "std": 0.5}, "in_window_fraction": 1.0}
    rep = {"spec": {"name": "s"}, "twin": {"test": 6, "source": "x"}, "counts": {"recipes": 8, "samples": 2, "runs": 16, "failed_runs": 0},
           "objectives": {"cycle_time_s": "mean time"}, "robust_best": {"count": 1, "recipes": [rec]}, "pareto_front": {"recipes": [rec]}}
    md = sweep_doc(rep).markdown()
    assert "recipe 4 (trial 4)" in md and "| head_speed_rpm | 390 |" in md and "| closure torque [Nm] | 1.8 | 0.01 |" in md


# --- the dashboard's server -------------------------------------------------------------


def _serve_in_thread(server) -> dict[str, BaseException | None]:
    got: dict[str, BaseException | None] = {"exc": None}

    def run() -> None:
        try:
            server.serve_forever(poll_interval=0.05)
        except BaseException as e:  # noqa: BLE001 - what leaves serve_forever is the point
            got["exc"] = e

    th = threading.Thread(target=run, daemon=True)
    th.start()
    got["thread"] = th  # type: ignore[assignment]
    return got


def _interrupting_app(environ, start_response):
    raise KeyboardInterrupt


def test_dashboard_server_keeps_a_ctrl_c_raised_inside_a_request():
    from wsgiref.simple_server import make_server

    from capper_tune.serve import make_dashboard_server

    # the standard library's server swallows it: a 500, and it keeps serving
    std = make_server("127.0.0.1", 0, _interrupting_app)
    got = _serve_in_thread(std)
    with pytest.raises(urllib.error.HTTPError) as ei:
        urllib.request.urlopen(f"http://127.0.0.1:{std.server_port}/", timeout=10)
    assert ei.value.code == 500
    assert got["thread"].is_alive() and got["exc"] is None  # type: ignore[union-attr]
    std.shutdown()
    std.server_close()
    # ours lets it out of serve_forever, as a Ctrl-C between requests does
    srv = make_dashboard_server(_interrupting_app, "127.0.0.1", 0)
    got = _serve_in_thread(srv)
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{srv.server_port}/", timeout=10)
    got["thread"].join(timeout=10)  # type: ignore[union-attr]
    srv.server_close()
    assert isinstance(got["exc"], KeyboardInterrupt)


# --- killed workers -----------------------------------------------------------------------

_ASK_THEN_DIE = """
import os, sys, optuna
from capper_tune.studies import open_study
s = open_study(sys.argv[1], "s", optuna.samplers.RandomSampler(seed=0))
s.enqueue_trial({"x": 0.25})
s.ask()  # the queued trial, now RUNNING
s.ask()  # a new trial: the sampler has run, the objective never will
os._exit(9)
"""


@pytest.mark.parametrize("kind", ["sqlite", "journal"])
def test_worker_killed_between_sampler_and_objective_is_recovered(tmp_path, kind, capsys):
    import subprocess
    import sys

    from capper_tune.studies import open_study

    url = f"sqlite:///{tmp_path}/s.db" if kind == "sqlite" else str(tmp_path / "s.journal")
    r = subprocess.run([sys.executable, "-c", _ASK_THEN_DIE, url], capture_output=True, text=True, timeout=120)
    assert r.returncode == 9, r.stderr
    st = open_study(url, "s", optuna.samplers.RandomSampler(seed=0))
    assert "recovered 2 interrupted trial(s)" in capsys.readouterr().out
    states = [t.state for t in st.trials]
    # both trials of the dead worker failed at once; the one with parameters is queued again
    assert states[:2] == [optuna.trial.TrialState.FAIL] * 2
    assert all(t.user_attrs.get("worker_pid") for t in st.trials[:2])


_HOLD_LOCK_THEN_DIE = """
import os, sys
from capper_tune._journal_lock import JournalLock
JournalLock(sys.argv[1]).acquire()
os._exit(9)
"""


def test_journal_lock_of_a_killed_worker_is_broken_at_once(tmp_path):
    import subprocess
    import sys

    from capper_tune._journal_lock import JournalLock

    j = tmp_path / "c.journal"
    j.touch()
    r = subprocess.run([sys.executable, "-c", _HOLD_LOCK_THEN_DIE, str(j)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 9, r.stderr
    assert (tmp_path / "c.journal.lock").is_symlink()  # left behind, as optuna's lock would be
    lock = JournalLock(str(j))
    lock._link.grace_period = None  # optuna's rule (break after 30 s) off: only ours can free it
    got: list[bool] = []
    th = threading.Thread(target=lambda: got.append(lock.acquire()), daemon=True)
    th.start()
    th.join(timeout=60)  # a guard against a hang, not a measure of speed
    assert got == [True]
    lock.release()
    assert not (tmp_path / "c.journal.lock").exists() and not (tmp_path / "c.journal.lock.owner").exists()


def test_journal_lock_still_waits_for_a_foreign_holder(tmp_path):
    import os
    import time

    from capper_tune._journal_lock import JournalLock

    j = tmp_path / "c.journal"
    j.touch()
    os.symlink(str(j), str(j) + ".lock")  # what plain optuna's lock makes, with no owner file
    got: list[bool] = []
    th = threading.Thread(target=lambda: got.append(JournalLock(str(j)).acquire()), daemon=True)
    th.start()
    time.sleep(1.5)
    assert not got and th.is_alive()  # still waiting: a live foreign process may hold it
    os.unlink(str(j) + ".lock")  # the foreign process releases
    th.join(timeout=60)
    assert got == [True]


# --- diagnose: metric names, notes on every candidate study, plots on the final one --------


def test_candidate_study_is_named_and_logs_log10_loss(tmp_path):
    import capper_tune as ct
    from capper_tune.identify.cases import prepare_cases
    from capper_tune.identify.diagnose.scoring import Model
    from capper_tune.identify.diagnose.search import DIAG_METRIC, fit_candidate

    ref = prepare_cases(ct.load_lab(), [6])[0]
    made: list[optuna.Study] = []
    url = f"sqlite:///{tmp_path}/s.db"
    fit_candidate(ref, Model({"slowing_torque_Nm": 0.6, "alpha": 1.0, "engagement_offset_deg": 0.0}), "viscous_friction",
                  trials=4, seed=0, storage=url, study_name="d-r1-viscous_friction", progress=False, studies=made)
    assert len(made) == 1
    st = optuna.load_study(study_name=made[0].study_name, storage=url)
    assert st.metric_names == [DIAG_METRIC] and DIAG_METRIC.startswith("diagnose loss = (final_angle_error_deg/2)^2")
    assert st.user_attrs["candidate"] == "viscous_friction"
    done = [t for t in st.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) >= 4  # the scan runs in whole batches
    assert all(t.user_attrs["log10_loss"] == pytest.approx(math.log10(t.value), abs=1e-12) for t in done)


def test_publish_diagnose_notes_every_candidate_study(tmp_path, capsys):
    from capper_tune.identify.diagnose.notes import publish_diagnose
    from optuna_dashboard._note import get_note

    url = f"sqlite:///{tmp_path}/s.db"
    studies = []
    for name, cand in (("diagnose-test-6-r1-current-aa", None), ("diagnose-test-6-r1-top_load_friction-bb", "top_load_friction"),
                       ("diagnose-test-6-r1-viscous_friction-cc", "viscous_friction")):
        st = optuna.create_study(storage=url, study_name=name)
        st.set_user_attr("candidate", cand or "current model refitted")
        st.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=3)
        studies.append(st)
    cands = [{"round": 1, "name": "top_load_friction", "accepted": True, "evidence": 0.6, "delta_bic": -4046.0, "heldout_loss": 33.7,
              "ref_loss": 2.0, "params": {"preload_N": 76.0}},
             {"round": 1, "name": "viscous_friction", "accepted": False, "evidence": -0.04, "delta_bic": 1463.0, "heldout_loss": 115.4,
              "ref_loss": 70.0, "params": {"b_Nms_per_rad": 0.0044}}]
    rep = {"reference_test": 6, "accepted": ["top_load_friction"], "thresholds": {"evidence": 0.25, "delta_bic": -10.0},
           "candidates": cands, "final_model": {"base": {"alpha": 1.02}, "effects": {"top_load_friction": {"preload_N": 76.0}}},
           "base_fit": {"alpha": 2.09}, "summary": {}, "reference_check": None,
           "tests": [{"test": 6, "series": "low", "before": {"final_angle_error_deg": -0.76, "closure_time_error_ms": -0.35, "torque_angle_rms_Nm": 0.076},
                      "after": {"final_angle_error_deg": 0.5, "closure_time_error_ms": 1.25, "torque_angle_rms_Nm": 0.05}}]}
    (tmp_path / "out").mkdir()
    plot = _png(tmp_path / "out" / "evidence.png", "green")
    publish_diagnose(rep, studies, [plot], artifacts=tmp_path / "art", report_path=tmp_path / "out" / "report.json")
    out = capsys.readouterr().out
    assert f"wrote page: {tmp_path / 'out' / 'report.html'}" in out and "wrote study notes: 3 candidate studies" in out
    final = studies[1]
    assert trial_artifact_urls(final) and all(f"/{final.best_trial._trial_id}/" in u for u in trial_artifact_urls(final))
    assert trial_artifact_urls(studies[0]) == [] and trial_artifact_urls(studies[2]) == []
    assert "| 1 | top_load_friction | yes | 0.6 | -4046 |" in get_note(final)
    assert "| 6 | low | -0.76 | 0.5 | -0.35 | 1.25 | 0.076 | 0.05 |" in get_note(final)  # the per-test table
    assert get_note(studies[2]).startswith("**This study:** round 1, candidate `viscous_friction`: evidence -0.04, dBIC 1463, not accepted.")
    assert get_note(studies[0]).startswith("**This study:** round 1, `current model refitted` (the round's baseline).")
    assert (tmp_path / "out" / "report.html").read_text().count("data:image/png;base64,") == 1
