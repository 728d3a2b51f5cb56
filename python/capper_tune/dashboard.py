"""``capper-tune dashboard``: optuna-dashboard on the stored studies (fit, diagnose, sweep).

It serves on the loopback interface by default: optuna-dashboard has no authentication,
so binding another interface exposes the studies (and the notes one can write into them)
to the network; the command says so when asked to.
"""

from __future__ import annotations

import argparse
import ipaddress
from pathlib import Path
from typing import Any

from capper_tune.errors import InputError
from capper_tune.paths import default_storage, storage_url

__all__ = ["dashboard_args", "dashboard_command", "is_loopback"]


def is_loopback(host: str) -> bool:
    """Whether ``host`` names the loopback interface (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _storage_file(url: str) -> Path | None:
    """The file a file-backed storage lives in (sqlite, journal), else None."""
    if url.startswith("sqlite:///"):
        return Path(url[len("sqlite:///"):])
    if url.endswith(".journal") and "://" not in url:
        return Path(url).expanduser()
    return None


def dashboard_args(a: argparse.Namespace) -> dict[str, Any]:
    """The arguments of ``optuna_dashboard.run_server``: ``storage`` (an optuna storage),
    ``host`` and ``port``; plus ``url`` to print. Refuses a storage file that does not
    exist (rather than creating an empty database) and a port out of range."""
    f = _storage_file(a.storage or default_storage())
    if f is not None and not f.is_file():  # checked first: storage_url would create its folder
        raise InputError("no study storage here yet: run capper-tune fit, diagnose or sweep first", path=f, key="--storage")
    url = storage_url(a.storage)
    if not 0 < a.port < 65536:
        raise InputError(f"must be 1-65535, got {a.port}", key="--port")
    from capper_tune.studies import make_storage

    host = a.host
    shown = f"[{host}]" if ":" in host else host
    from capper_tune.publish import artifact_dir

    return {"storage": make_storage(url), "host": host, "port": a.port, "url": f"http://{shown}:{a.port}/", "storage_url": url,
            "artifacts": artifact_dir(url, getattr(a, "artifacts", None))}


def dashboard_command(a: argparse.Namespace) -> int:
    """Start optuna-dashboard and block until interrupted (Ctrl-C stops it: exit 0)."""
    import optuna
    import optuna_dashboard

    args = dashboard_args(a)
    names = optuna.get_all_study_names(args["storage"])
    print(f"studies in {args['storage_url']}: {', '.join(names) if names else '(none yet)'}")
    if not is_loopback(args["host"]):
        print(f"warning: serving on {args['host']}, not loopback; optuna-dashboard has no authentication")
    art = args["artifacts"]
    store = None
    if art.is_dir():
        from optuna.artifacts import FileSystemArtifactStore

        store = FileSystemArtifactStore(str(art))
        print(f"artifacts (plots attached to the studies) from {art}")
    else:
        print(f"no artifact folder {art} yet: the studies' plots will not show")
    # optuna-dashboard's WSGI app on a server that does not lose a Ctrl-C (capper_tune.serve)
    from capper_tune.serve import make_dashboard_server

    try:
        srv = make_dashboard_server(optuna_dashboard.wsgi(args["storage"], artifact_store=store), args["host"], args["port"])
    except OSError as e:  # e.g. the port is taken
        raise InputError(f"cannot serve on {args['host']}:{args['port']}: {e.strerror or e}", key="--port") from None
    print(f"optuna-dashboard on {args['url']} (Ctrl-C to stop)", flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        print("dashboard stopped")
    finally:
        srv.server_close()
    return 0
