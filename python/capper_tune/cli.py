"""The ``capper-tune`` command line. It parses arguments and calls the job modules.

Exit codes: 0 ok, 2 bad input (one line naming the file, line, column or key; also a
storage file that is not a SQLite database), 3 a simulation failure (naming the time and
the signal), 4 a storage or output failure (a full disk, a read-only folder, a missing
permission, a lost database connection: one line naming the path or the URL, without its
password, and the cause), 130 interrupted, 141 the output pipe was closed (``| head``).
``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import threading
import traceback
from collections.abc import Sequence

from capper_tune.errors import InputError, SimulationError, StorageError

ARTIFACTS_FLAG_HELP = "folder of the plots attached to the study (default: artifacts/ beside the storage file)"

__all__ = ["entry", "main"]

EXIT_OK, EXIT_INPUT, EXIT_SIM, EXIT_STORAGE, EXIT_INTERRUPT, EXIT_PIPE = 0, 2, 3, 4, 130, 141


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so main() owns the exit code."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(f"{self.prog}: {message}")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", metavar="DIR", help="lab campaign folder (default: the bundled one)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


def _fidelity(p: argparse.ArgumentParser, default: str = "averaged") -> None:
    p.add_argument("--fidelity", choices=["averaged", "switching"], default=default)


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="capper-tune", description="Digital twin and tuning engine for servo capping machines.")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="simulate one lab test's recipe (or a config file)")
    s.add_argument("--test", type=int, help="lab test number")
    s.add_argument("--config", metavar="FILE.toml", help="a machine config instead of a lab test")
    _common(s)
    _fidelity(s)
    s.add_argument("--out", metavar="FILE.parquet|FILE.csv")
    s.add_argument("--summary", metavar="FILE.json")
    s.add_argument("--plot", metavar="FILE.png")

    f = sub.add_parser("fit", help="fit slowing torque and alpha to a reference test, or the whole campaign (--tests)")
    f.add_argument("--test", type=int, default=None, help="the reference test (default 6)")
    f.add_argument("--tests", metavar="SPEC", default=None, help="campaign fit on these tests: all, 1-20, 1-5,11-15")
    f.add_argument("--folds", type=int, default=None, help="cross-validation folds of --tests (default 5, or one per test where fewer tests)")
    _common(f)
    f.add_argument("--trials", type=int, default=None, help="total trials the study should reach")
    _fidelity(f)
    f.add_argument("--storage", metavar="URL", help="optuna storage URL or *.journal file (default sqlite:///studies/capper.db)")
    f.add_argument("--study", metavar="NAME", help="study name (default fit-test-N)")
    f.add_argument("--jobs", type=int, default=1, help="parallel optuna workers in this process")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--report", metavar="FILE.json", default=None)
    f.add_argument("--plots", metavar="DIR", default=None)
    f.add_argument("--no-validate", action="store_true", help="skip the 20-test validation (workers)")
    f.add_argument("--artifacts", metavar="DIR", help=ARTIFACTS_FLAG_HELP)

    d = sub.add_parser("diagnose", help="find the missing physical effect, add it, report before/after")
    d.add_argument("--test", type=int, default=None, help="the reference test (default 6)")
    d.add_argument("--tests", metavar="SPEC", default=None, help="campaign diagnose on these tests: all, 1-20, 1-5,11-15")
    d.add_argument("--folds", type=int, default=None, help="cross-validation folds of --tests (default 5, or one per test where fewer tests)")
    d.add_argument("--candidates", metavar="E1,E2", default=None, help="candidate effects of --tests (default: the library's)")
    d.add_argument("--study", metavar="NAME", help="study name prefix of --tests (default diagnose-tests-SPEC)")
    d.add_argument("--interval-draws", type=int, default=None, metavar="N",
                   help="with --tests: parameter draws per fold of the 90 %% intervals (default 32; more draws, "
                        "finer intervals, longer run)")
    d.add_argument("--tester-prior", action="store_true", default=None,
                   help="with --tests: the tester curves' prior on the population's alpha_mean, N(1, (cv/sqrt(n))^2), "
                        "and the search's nominal start point (see the README: it helps where the model can explain the "
                        "samples at alpha near 1, and makes the population degenerate where it cannot)")
    _common(d)
    d.add_argument("--storage", metavar="URL")
    d.add_argument("--report", metavar="FILE.json", default=None)
    d.add_argument("--plots", metavar="DIR", default=None)
    d.add_argument("--max-effects", type=int, default=2)
    d.add_argument("--trials", type=int, default=None, help="trials per candidate study")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--artifacts", metavar="DIR", help=ARTIFACTS_FLAG_HELP)
    _fidelity(d)

    w = sub.add_parser("sweep", help="sweep capping recipes over many parallel runs")
    w.add_argument("--spec", metavar="FILE.toml")
    w.add_argument("--twin", metavar="REPORT.json",
                   help="sweep the twin of a campaign report (fit --tests / diagnose --tests): its model on the spec's "
                        "twin.test, alpha drawn from its population; wins over the spec's twin.diagnose_report, no fit study")
    _common(w)
    w.add_argument("--runs", type=int, default=None, help="number of recipes")
    w.add_argument("--samples", type=int, default=None, help="Monte Carlo draws per recipe")
    w.add_argument("--storage", metavar="URL")
    w.add_argument("--study", metavar="NAME")
    w.add_argument("--out", metavar="FILE.parquet")
    w.add_argument("--jobs", type=int, default=None, help="threads in the core (default: all cores)")
    w.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://127.0.0.1:8786")
    w.add_argument("--report", metavar="FILE.json")
    w.add_argument("--plots", metavar="DIR")
    w.add_argument("--seed", type=int, default=0)
    w.add_argument("--artifacts", metavar="DIR", help=ARTIFACTS_FLAG_HELP)

    b = sub.add_parser("dashboard", help="open optuna-dashboard on the stored studies")
    b.add_argument("--storage", metavar="URL")
    b.add_argument("--host", default="127.0.0.1")
    b.add_argument("--port", type=int, default=8080)
    b.add_argument("--artifacts", metavar="DIR", help="artifact folder to serve (default: artifacts/ beside the storage file)")
    b.add_argument("--debug", action="store_true")
    return ap


def _dispatch(a: argparse.Namespace) -> int:
    if a.command == "simulate":
        from capper_tune.twin.command import simulate_command

        return simulate_command(a)
    if a.command == "fit":
        if a.tests is not None:
            if a.test is not None:
                raise InputError("give either --test N (one reference test) or --tests SPEC (the campaign), not both", key="--tests")
            from capper_tune.identify.campaign_run import campaign_command

            return campaign_command(a)
        if a.folds is not None:
            raise InputError("only with --tests SPEC", key="--folds")
        a.test = 6 if a.test is None else a.test
        from capper_tune.identify.fit import fit_command

        return fit_command(a)
    if a.command == "diagnose":
        if a.tests is not None:
            if a.test is not None:
                raise InputError("give either --test N (one reference test) or --tests SPEC (the campaign), not both", key="--tests")
            from capper_tune.identify.campaign_diagnose import campaign_diagnose_command

            return campaign_diagnose_command(a)
        for flag, v in (("--folds", a.folds), ("--candidates", a.candidates), ("--study", a.study), ("--tester-prior", a.tester_prior),
                        ("--interval-draws", a.interval_draws)):
            if v is not None:
                raise InputError("only with --tests SPEC", key=flag)
        a.test = 6 if a.test is None else a.test
        from capper_tune.identify.diagnose.run import diagnose_command

        return diagnose_command(a)
    if a.command == "sweep":
        from capper_tune.sweep.command import sweep_command

        return sweep_command(a)
    if a.command == "dashboard":
        from capper_tune.dashboard import dashboard_command

        return dashboard_command(a)
    raise InputError(f"unknown command {a.command!r}")


_INTERRUPTED = "capper-tune: interrupted; stored results are intact"


def _during_interrupt(e: BaseException) -> bool:
    """Whether ``e`` was raised while a KeyboardInterrupt was being handled."""
    seen: set[int] = set()
    x: BaseException | None = e
    while x is not None and id(x) not in seen:
        if isinstance(x, KeyboardInterrupt):
            return True
        seen.add(id(x))
        x = x.__cause__ or x.__context__
    return False


def _drop_traceback(record: logging.LogRecord) -> bool:
    record.exc_info = None
    record.exc_text = None
    return True


def _library_tracebacks(show: bool) -> None:
    """Libraries log some failures with a traceback: optuna each failed trial, SQLAlchemy
    (through Python's last-resort handler) a cursor it cannot close while Ctrl-C unwinds.
    Keep their one-line message; show the traceback only with ``--debug``."""
    for target in (logging.getLogger("optuna.study._optimize"), logging.lastResort):
        if target is not None:
            (target.removeFilter if show else target.addFilter)(_drop_traceback)


def _storage_failure(e: StorageError, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"capper-tune: storage failure: {e}", file=sys.stderr)
    return EXIT_STORAGE


def _quiet_threads(show: bool) -> None:
    """A library thread that dies on a lost storage (optuna's heartbeat thread) would print
    its traceback; the main thread meets the same failure on its next write and reports it
    in one line. Show thread tracebacks only with ``--debug``."""
    if show:
        threading.excepthook = threading.__excepthook__
        return

    def hook(args: threading.ExceptHookArgs) -> None:
        if args.exc_type is SystemExit:
            return
        from capper_tune.failures import classify

        known = classify(args.exc_value) if args.exc_value is not None else None
        if known is None:  # not a storage failure: keep Python's report
            threading.__excepthook__(args)

    threading.excepthook = hook
    sys.unraisablehook = _unraisable if not show else sys.__unraisablehook__


def _unraisable(u: sys.UnraisableHookArgs) -> None:
    """A Ctrl-C that landed in a finaliser is recorded (:mod:`capper_tune.interrupt`) and
    acted on; do not print it as "Exception ignored"."""
    if u.exc_type is not None and issubclass(u.exc_type, KeyboardInterrupt):
        return
    sys.__unraisablehook__(u)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (never raises for expected failures)."""
    from capper_tune import interrupt

    interrupt.reset()
    try:
        code = _main(argv)
    finally:
        interrupt.uninstall()
    was_requested = interrupt.requested()
    # The request is spent on this exit code: an in-process caller's next call of the
    # library (whose interrupt.check() would raise it again) does not inherit it.
    interrupt.reset()
    if code != EXIT_INTERRUPT and was_requested:
        print(_INTERRUPTED, file=sys.stderr)
        return EXIT_INTERRUPT
    return code


def _main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    _library_tracebacks(show=debug)
    _quiet_threads(show=debug)
    try:
        a = build_parser().parse_args(argv)
        if a.command != "dashboard":  # the dashboard's way to stop is Ctrl-C, exit 0
            from capper_tune import interrupt

            interrupt.install()  # records Ctrl-C, so that one swallowed on its way still exits 130
        if getattr(a, "jobs", None) is not None and a.jobs < 1:
            raise InputError(f"must be >= 1, got {a.jobs}", key="--jobs")
        code = _dispatch(a)
        sys.stdout.flush()  # a closed pipe surfaces here, not at interpreter exit
        return code
    except InputError as e:
        if debug:
            traceback.print_exc()
        print(f"capper-tune: error: {e}", file=sys.stderr)
        return EXIT_INPUT
    except SimulationError as e:
        if debug:
            traceback.print_exc()
        print(f"capper-tune: simulation failed: {e}", file=sys.stderr)
        return EXIT_SIM
    except StorageError as e:
        return _storage_failure(e, debug)
    except KeyboardInterrupt:
        print(_INTERRUPTED, file=sys.stderr)
        return EXIT_INTERRUPT
    except BrokenPipeError:  # e.g. `capper-tune simulate ... | head`: stop quietly
        try:  # the interpreter flushes stdout again at exit; send that to /dev/null
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_PIPE
    except Exception as e:  # storage and output failures, the core's typed errors
        from capper_tune import _core
        from capper_tune.failures import classify

        if _during_interrupt(e):  # e.g. optuna's own cleanup failing as Ctrl-C unwinds it
            if debug:
                traceback.print_exc()
            print(_INTERRUPTED, file=sys.stderr)
            return EXIT_INTERRUPT
        known = classify(e)  # also when it surfaces inside optuna or SQLAlchemy
        if isinstance(known, StorageError):
            return _storage_failure(known, debug)
        if isinstance(known, InputError):
            if debug:
                traceback.print_exc()
            print(f"capper-tune: error: {known}", file=sys.stderr)
            return EXIT_INPUT
        if isinstance(e, _core.DivergedError):
            code, what = EXIT_SIM, "simulation failed"
        elif isinstance(e, _core.InvalidParameterError | _core.InvalidTableError):
            code, what = EXIT_INPUT, "invalid parameter"
        else:
            raise
        if debug:
            traceback.print_exc()
        print(f"capper-tune: {what}: {e}", file=sys.stderr)
        return code


def entry() -> None:
    """Console-script entry point."""
    code = main()
    _before_exit()
    sys.exit(code)


def _before_exit() -> None:
    """Close the storages' connections, then move every object to gc's permanent
    generation, so the interpreter's teardown does not walk them again.

    Freeing the imported modules' objects at exit took 0.5-0.8 s of a sweep's 7 s
    (optuna, SQLAlchemy, pandas, scipy, matplotlib: a quarter of a million objects),
    work the operating system does at once when the process ends. The atexit handlers
    (logging's flush, a Dask cluster's close) and the flush of stdout and stderr still
    run. What the freeze leaves unfreed is memory, and the connections a finalizer
    would have closed: those are closed here first, so SQLite's write-ahead log is
    checkpointed into the database file as before (``studies.close_storages``). Every
    file this package writes is closed by its own ``with`` before ``main`` returns."""
    studies = sys.modules.get("capper_tune.studies")  # not imported by --help, for one
    if studies is not None:
        studies.close_storages()
    gc.freeze()


if __name__ == "__main__":
    entry()
