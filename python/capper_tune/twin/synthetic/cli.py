"""``python -m capper_tune.twin.synthetic OUT [--seed S] [--effect NAME] [NAME=VALUE ...]``:
write a synthetic campaign from the command line.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from capper_tune.errors import InputError
from capper_tune.twin.synthetic.campaign import _TRUTH, generate_campaign

__all__ = ["main"]



# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------


def _param(text: str) -> tuple[str, float]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    k, v = text.split("=", 1)
    try:
        return k.strip(), float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {v!r}") from None


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m capper_tune.twin.synthetic OUT_DIR [--effect NAME --param K=V ...]``."""
    ap = argparse.ArgumentParser(
        prog="python -m capper_tune.twin.synthetic",
        description="Generate a synthetic capping campaign in the lab formats.",
    )
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--effect", default=None, help="effect to plant (capper_tune.twin.effects)")
    ap.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--alpha-nominal", type=float, default=1.15)
    ap.add_argument("--slowing-torque", type=float, default=0.6, help="set on the machine [Nm]")
    ap.add_argument("--true-slowing-torque", type=float, default=None, help="applied [Nm]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-low", type=int, default=10)
    ap.add_argument("--n-high", type=int, default=10)
    ap.add_argument("--fidelity", choices=("averaged", "switching"), default="averaged")
    ap.add_argument("--template", type=Path, default=None, help="lab folder to start from")
    a = ap.parse_args(argv)
    try:
        truth = generate_campaign(
            a.out_dir,
            effect=a.effect,
            effect_params=dict(a.param),
            alpha_nominal=a.alpha_nominal,
            slowing_torque_Nm=a.slowing_torque,
            true_slowing_torque_Nm=a.true_slowing_torque,
            seed=a.seed,
            n_low=a.n_low,
            n_high=a.n_high,
            fidelity=a.fidelity,
            template=a.template,
        )
    except InputError as e:
        print(f"error: {e}")
        return 2
    print(f"wrote {len(truth['tests'])} tests to {a.out_dir} (truth: {a.out_dir / _TRUTH})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
