"""What a job leaves in its optuna study for optuna-dashboard: metric names, a note, plots.

- :func:`loss_metric_name` names a loss after its terms, for ``study.set_metric_names``.
- :func:`artifact_dir` is where the plots go: a folder ``artifacts`` beside a file
  storage (``studies/artifacts`` for ``sqlite:///studies/capper.db``, the journal's folder
  for a ``*.journal``), ``studies/artifacts`` in the working directory for a server
  storage, or ``--artifacts DIR``. ``capper-tune dashboard`` serves the same folder.
- :func:`publish` writes the study note (optuna-dashboard's note API, Markdown) and
  attaches the plots to one trial (the best one) as artifacts of an
  ``optuna.artifacts.FileSystemArtifactStore``.

optuna refuses to change a finished trial (``UpdateFinishedTrialError``), so
``optuna.artifacts.upload_artifact`` cannot attach a file to the best trial once it is
known. optuna-dashboard also lists a trial's artifacts from the *study's* system
attributes (key ``dashboard:artifacts:<trial_id>:<artifact_id>``, the format of its own
uploads), and a study stays writable, so that is where the meta goes. A re-run replaces
the artifacts it attached before (same study, any trial) instead of piling up copies.
"""

from __future__ import annotations

import json
import mimetypes
import uuid
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import optuna
from optuna.artifacts import FileSystemArtifactStore

from capper_tune.paths import default_storage
from capper_tune.summary import Doc

__all__ = ["artifact_dir", "loss_metric_name", "publish", "set_metric_names", "share", "trial_artifact_urls"]

#: study system attribute listing the (trial id, artifact id) pairs this package attached
_OURS = "capper_tune:artifacts"
_DASHBOARD_PREFIX = "dashboard:artifacts:"


def loss_metric_name(what: str, scales: Mapping[str, float]) -> str:
    """``"<what> loss = (final_angle_error_deg/2)^2 + ..."``: the loss as the formula of its
    terms and their scales (a missing event costs 1e4 in place of its term)."""
    return f"{what} loss = " + " + ".join(f"({k}/{v:g})^2" for k, v in scales.items())


def set_metric_names(study: optuna.Study, names: Sequence[str]) -> None:
    """``study.set_metric_names`` (experimental in some optuna versions: no warning)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        study.set_metric_names(list(names))


def _storage_file(url: str) -> Path | None:
    if url.startswith("sqlite:///"):
        return Path(url[len("sqlite:///"):])
    if url.endswith(".journal") and "://" not in url:
        return Path(url).expanduser()
    return None


def artifact_dir(storage: str | None, override: str | Path | None = None) -> Path:
    """The artifact folder for a ``--storage`` value (see the module docstring)."""
    if override:
        return Path(override).expanduser()
    f = _storage_file(storage or default_storage())
    return f.parent / "artifacts" if f is not None else Path("studies") / "artifacts"


def _remove_ours(study: optuna.Study, store: FileSystemArtifactStore) -> None:
    storage, sid = study._storage, study._study_id
    old = json.loads(storage.get_study_system_attrs(sid).get(_OURS, "[]"))
    for trial_id, aid in old:
        try:
            store.remove(aid)
        except Exception:  # already gone (removed in the dashboard, or another folder)
            pass
        storage.set_study_system_attr(sid, f"{_DASHBOARD_PREFIX}{trial_id}:{aid}", json.dumps(None))


def _save_note() -> Callable[[optuna.Study, str], None]:
    """optuna-dashboard's ``save_note``, without its web app.

    ``import optuna_dashboard`` runs the package's ``__init__``, which imports the whole
    dashboard server and, through ``optuna.importance``, scikit-learn: 0.5-0.7 s of every
    fit, diagnose and sweep, for one function that only reads and writes the study's
    system attributes. Its module (``optuna_dashboard/_note.py``, which imports optuna
    alone) is loaded here from the installed package on its own; with any other layout
    the package's public ``save_note`` is used. It is the dashboard's own code either
    way, so the note is the one the dashboard reads (``tests/test_see.py``)."""
    global _SAVE_NOTE
    if _SAVE_NOTE is None:
        try:
            import importlib.util

            pkg = importlib.util.find_spec("optuna_dashboard")  # locates, runs nothing
            origin = Path(pkg.origin).with_name("_note.py") if pkg is not None and pkg.origin else None
            spec = importlib.util.spec_from_file_location("capper_tune._dashboard_note", origin) if origin is not None and origin.is_file() else None
            if spec is None or spec.loader is None:
                raise ImportError("no optuna_dashboard/_note.py")
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            _SAVE_NOTE = mod.save_note
        except Exception:  # another layout of optuna-dashboard: its public import
            from optuna_dashboard import save_note

            _SAVE_NOTE = save_note
    return _SAVE_NOTE


_SAVE_NOTE: Callable[[optuna.Study, str], None] | None = None


def publish(study: optuna.Study, *, note: str, plots: Sequence[Path] = (), trial: optuna.trial.FrozenTrial | None = None,
            artifacts: Path | None = None) -> list[str]:
    """Save ``note`` (Markdown) as the study's note and attach ``plots`` to ``trial``.

    Returns the dashboard URL path of each attached plot (``/artifacts/<study>/<trial>/<id>``).
    """
    _save_note()(study, note)
    if trial is None or not plots or artifacts is None:
        return []
    artifacts.mkdir(parents=True, exist_ok=True)
    store = FileSystemArtifactStore(str(artifacts))
    _remove_ours(study, store)
    storage, sid = study._storage, study._study_id
    ours: list[tuple[int, str]] = []
    urls = []
    for p in plots:
        aid = str(uuid.uuid4())
        with open(p, "rb") as fh:
            store.write(aid, fh)
        mime, enc = mimetypes.guess_type(p.name)
        meta = {"artifact_id": aid, "filename": p.name, "mimetype": mime or "application/octet-stream", "encoding": enc}
        storage.set_study_system_attr(sid, f"{_DASHBOARD_PREFIX}{trial._trial_id}:{aid}", json.dumps(meta))
        ours.append((trial._trial_id, aid))
        urls.append(f"/artifacts/{sid}/{trial._trial_id}/{aid}")
    storage.set_study_system_attr(sid, _OURS, json.dumps(ours))
    return urls


def trial_artifact_urls(study: optuna.Study) -> list[str]:
    """The dashboard URL paths of the artifacts :func:`publish` attached to the study."""
    ours = json.loads(study._storage.get_study_system_attrs(study._study_id).get(_OURS, "[]"))
    return [f"/artifacts/{study._study_id}/{t}/{a}" for t, a in ours]


def share(study: optuna.Study, doc: Doc, plots: Sequence[Path], *, trial: optuna.trial.FrozenTrial | None, artifacts: Path,
          report_path: Path) -> None:
    """The end of every job: ``report.html`` beside ``report_path``, the study note and the
    plots as artifacts of ``trial``; prints where each went."""
    from capper_tune.report_html import write_html

    where = f"study '{study.study_name}'" + (f", plots attached to trial {trial.number}" if trial is not None and plots else "")
    doc.p(f"Written by capper-tune: {where}; report {report_path.name} beside this page.")
    page = write_html(report_path.with_suffix(".html"), doc, plots)
    print(f"wrote page: {page}")
    urls = publish(study, note=doc.markdown(), plots=plots, trial=trial, artifacts=artifacts)
    print(f"wrote study note: '{study.study_name}'" + (f"; {len(urls)} plots on trial {trial.number} in {artifacts}" if urls and trial is not None else ""))
