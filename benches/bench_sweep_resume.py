"""A long sweep killed with -9 half-way, then resumed: exact, and within a memory bound.

    python benches/bench_sweep_resume.py [--runs 5000] [--samples 20] [--dir DIR]

1. a quick fit (40 trials) for the twin, in a fresh folder;
2. ``capper-tune sweep --runs R --samples S`` under ``/usr/bin/time -v``, killed with
   SIGKILL once half of its checkpoint parts are on disk;
3. the same command again (under ``/usr/bin/time -v``), which resumes.

It prints the parts before the kill, both wall times, both peak RSS, and checks that the
parquet holds every (recipe, sample) exactly once and the study one COMPLETE trial per
recipe. A figure, not a test: it asserts nothing about time; it exits 1 if the result is
not exact or the peak memory is above 1 GB.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import pandas as pd


def _exe() -> str:
    return str(Path(sys.executable).with_name("capper-tune"))


def _peak_mb(log: Path) -> float:
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", log.read_text())
    return int(m.group(1)) / 1024 if m else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5000)
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--dir", default=None)
    a = ap.parse_args()
    d = Path(a.dir or tempfile.mkdtemp(prefix="sweep-resume-"))
    d.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    subprocess.run([_exe(), "fit", "--trials", "40", "--no-validate"], cwd=d, check=True,
                   stdout=subprocess.DEVNULL, env=env)
    argv = [_exe(), "sweep", "--runs", str(a.runs), "--samples", str(a.samples)]
    total = a.runs * a.samples
    per_part = max(1, 1024 // a.samples) * a.samples  # the default spec's batch_runs
    parts_expected = -(-total // per_part)
    t0 = time.monotonic()
    with open(d / "first.err", "wb") as err:
        p = subprocess.Popen(["/usr/bin/time", "-v", "-o", str(d / "first.time"), *argv], cwd=d,
                             stdout=subprocess.DEVNULL, stderr=err, env=env)
    glob = "out/sweep-*/runs.parquet.parts/*/part-*.parquet"
    while len(list(d.glob(glob))) < parts_expected // 2:
        if p.poll() is not None:
            print("the sweep ended before half-way:", (d / "first.err").read_text()[-2000:])
            return 1
        time.sleep(0.05)
    # SIGKILL the sweep itself (the child of /usr/bin/time)
    child = int(subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True, text=True).stdout.split()[0])
    os.kill(child, signal.SIGKILL)
    p.wait()
    t_first = time.monotonic() - t0
    parts_before = len(list(d.glob(glob)))
    t0 = time.monotonic()
    r = subprocess.run(["/usr/bin/time", "-v", "-o", str(d / "second.time"), *argv], cwd=d,
                       capture_output=True, text=True, env=env)
    t_second = time.monotonic() - t0
    if r.returncode != 0:
        print(r.stderr[-3000:])
        return 1
    runs = pd.read_parquet(next(d.glob("out/sweep-*/runs.parquet")), columns=["recipe", "sample"])
    pairs = runs.drop_duplicates()
    exact_runs = len(runs) == total and len(pairs) == total and set(runs["recipe"]) == set(range(a.runs))
    st = optuna.storages.RDBStorage(f"sqlite:///{d}/studies/capper.db")
    name = next(n for n in optuna.get_all_study_names(st) if n.startswith("sweep-"))
    trials = optuna.load_study(study_name=name, storage=st).get_trials(deepcopy=False)
    recipes = [t.user_attrs["sweep"]["recipe"] for t in trials]
    exact_study = (sorted(recipes) == list(range(a.runs))
                   and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials))
    peak = max(_peak_mb(d / "first.time"), _peak_mb(d / "second.time"))
    print(f"sweep {a.runs} recipes x {a.samples} draws = {total} runs, {parts_expected} parts; folder {d}")
    print(f"killed -9 after {t_first:.0f} s with {parts_before} parts on disk; resumed in {t_second:.0f} s "
          f"({r.stdout.strip().splitlines()[2] if len(r.stdout.splitlines()) > 2 else ''})")
    print(f"parquet: {len(runs)} rows, {len(pairs)} distinct (recipe, sample): "
          f"{'every run exactly once' if exact_runs else 'NOT EXACT'}")
    print(f"study '{name}': {len(trials)} trials over {len(set(recipes))} recipes: "
          f"{'every recipe once, all COMPLETE' if exact_study else 'NOT EXACT'}")
    print(f"peak RSS: first run {_peak_mb(d / 'first.time'):.0f} MB, resumed run {_peak_mb(d / 'second.time'):.0f} MB "
          f"(bound 1024 MB)")
    return 0 if exact_runs and exact_study and peak <= 1024 else 1


if __name__ == "__main__":
    sys.exit(main())
