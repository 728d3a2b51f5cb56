"""``capper-tune simulate``: one run of the twin, printed and written where asked."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import capper_tune as ct
from capper_tune.errors import InputError
from capper_tune.paths import atomic_write, check_output, write_text
from capper_tune.plots import plot_simulation

__all__ = ["simulate_command"]


def _config_inputs(path: Path) -> list[Path]:
    """A config file and the files it reads (its cam sheet, its tester folder): outputs may
    not overwrite any of them."""
    import tomllib

    out = [path]
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return out
    sheet = (doc.get("recipe") or {}).get("cam_sheet")
    tdir = (doc.get("cap") or {}).get("tester_dir")
    for rel in (sheet, tdir):
        if isinstance(rel, str) and rel:
            out.append(path.parent / rel)
    return out


def simulate_command(a: argparse.Namespace) -> int:
    """``capper-tune simulate``: one run of a lab test's recipe or of a config file; prints
    the summary and writes the trace, the summary JSON and the plot where asked."""
    if (a.test is None) == (a.config is None):
        raise InputError("give exactly one of --test N or --config FILE.toml", key="--test")
    inputs: list[Path] = []
    if a.config is not None:
        cfg = ct.load_config(a.config)
        inputs.extend(_config_inputs(Path(a.config)))
    else:
        lab = ct.load_lab(a.data)
        inputs.append(lab.root)
        cfg = ct.config_for_test(lab, a.test)
    if a.plot and Path(a.plot).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise InputError("expected a .png, .pdf or .svg file", path=a.plot, key="--plot")
    if a.out and Path(a.out).suffix not in (".parquet", ".csv"):
        raise InputError("expected a .parquet or .csv file", path=a.out, key="--out")
    outs = {k: check_output(v, inputs, f"--{k}") for k, v in (("out", a.out), ("summary", a.summary), ("plot", a.plot)) if v}
    res = ct.simulate(cfg, a.fidelity)
    s = res.summary
    print(f"{cfg.label} [{a.fidelity}]: {s['steps']} steps in {s['wall_time_s'] * 1e3:.1f} ms")
    for k in ("final_wrap_angle_deg", "closure_time_ms", "closure_torque_Nm", "t_contact_s", "t_slowing_s", "t_stop_s",
              "cycle_time_s", "peak_rot_torque_Nm", "peak_vert_torque_Nm", "max_vert_error_capping_mm"):
        print(f"  {k:28s} {s[k]:10.4f}")
    if a.fidelity == "switching":
        print(f"  {'switching_freq_rot_hz':28s} {s['switching_freq_rot_hz']:10.0f}")
    if "out" in outs:
        p = outs["out"]
        if p.suffix not in (".csv", ".parquet"):
            raise InputError("expected a .parquet or .csv file", path=p, key="--out")
        with atomic_write(p) as tmp:
            if p.suffix == ".csv":
                res.frame.to_csv(tmp, index=False)
            else:
                res.frame.to_parquet(tmp, index=False)
        print(f"wrote trace: {p}")
    if "summary" in outs:
        write_text(outs["summary"], json.dumps({k: (v if not isinstance(v, float) or v == v else None) for k, v in s.items()}, indent=2))
        print(f"wrote summary: {outs['summary']}")
    if "plot" in outs:
        plot_simulation(res.frame, s, cfg.machine.container.thread_pitch_mm, outs["plot"], f"{cfg.label} [{a.fidelity}]")
        print(f"wrote plot: {outs['plot']}")
    return 0
