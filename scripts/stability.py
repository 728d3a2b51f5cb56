"""Measure the campaign diagnose's stability: run ``capper-tune diagnose --tests A`` and
``--tests B`` on one campaign (by default the two series of the bundled lab, 1-10 and
11-20; or reuse their reports), then print a markdown table of every fitted parameter
the two share: each value with its 95 % interval, and whether the two intervals overlap
(the issue's test: "the effect parameters agree within their intervals").

    python scripts/stability.py [--data DIR] [--a 1-10] [--b 11-20] [--out out/stability] [--reuse]

A measuring tool, not part of the method.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from shared_campaigns import diagnose  # the same folder


def run(spec: str, data: Path | None, out: Path, reuse: bool) -> dict:
    tag = spec.replace(",", "_")
    args = ["--tests", spec, "--storage", f"sqlite:///{(out / (tag + '.db')).resolve()}"] + (["--data", str(data)] if data is not None else [])
    return diagnose(args, out / tag / "report.json", reuse)


def table(a: dict, b: dict, la: str, lb: str) -> list[str]:
    ua, ub = a["uncertainty"], b["uncertainty"]
    rows = [f"| parameter | --tests {la} | --tests {lb} | intervals overlap |", "|---|---|---|---|"]
    for name in sorted(set(ua) | set(ub)):
        if name not in ua or name not in ub:
            only = la if name in ua else lb
            u = ua.get(name) or ub[name]
            rows.append(f"| {name} | {_cell(u) if name in ua else 'not in the model'} | {_cell(u) if name in ub else 'not in the model'} | only in {only} |")
            continue
        x, y = ua[name], ub[name]
        ok = max(x["lo95"], y["lo95"]) <= min(x["hi95"], y["hi95"])
        rows.append(f"| {name} | {_cell(x)} | {_cell(y)} | {'yes' if ok else '**no**'} |")
    rows.append(f"| accepted | {', '.join(a['accepted']) or 'nothing'} | {', '.join(b['accepted']) or 'nothing'} | |")
    return rows


def _cell(u: dict) -> str:
    flag = "" if u.get("identifiable", True) else " (not identifiable)"
    return f"{u['value']:.4g} [{u['lo95']:.4g}, {u['hi95']:.4g}]{flag}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="campaign folder (default: the bundled lab)")
    ap.add_argument("--a", default="1-10")
    ap.add_argument("--b", default="11-20")
    ap.add_argument("--out", type=Path, default=Path("out/stability"))
    ap.add_argument("--reuse", action="store_true", help="reuse existing reports")
    o = ap.parse_args()
    ra, rb = run(o.a, o.data, o.out, o.reuse), run(o.b, o.data, o.out, o.reuse)
    print("\n".join(table(ra, rb, o.a, o.b)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
