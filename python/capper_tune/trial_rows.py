"""The private-table fast path: a batch of finished trials written into optuna's own
RDB tables as multi-row inserts (SQLite only).

Checked against optuna 5.1.0 with SQLAlchemy 2.1 (``pyproject.toml`` pins ``optuna<5.2``);
``tests/test_sweep.py::test_store_trials_equals_add_trials`` compares its rows with
``add_trials``'. On the trials of a 500-recipe sweep it writes 0.21 ms a trial against
19 ms through ``add_trials`` (``benches/bench_trial_writes.py``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import optuna


def store_trials(study: optuna.Study, trials: Sequence[optuna.trial.FrozenTrial]) -> list[int] | None:
    """``study.add_trials(trials)`` for finished trials, in one transaction on an RDB
    storage.

    optuna's RDB storage writes a trial's every parameter, value and attribute in a
    query and an upsert of its own through the ORM, about 50 ms per sweep trial, which on
    SQLite cost more than the runs themselves. Here the rows go to optuna's own tables
    (its table models) in a few multi-row inserts in one transaction: the same rows, the
    trial numbers counted as optuna counts them (trials of the study with a smaller id),
    the parameter distributions checked against the study's. It is used on SQLite only,
    where the ORM cost is the bottleneck and one writer holds the database at a time;
    other storages (PostgreSQL and other RDBs, journal, in-memory) take optuna's public
    ``add_trials``, and so does SQLite should optuna's private table models not be there
    (another optuna version). Returns the trial numbers (None from ``add_trials``).
    """
    backend = getattr(study._storage, "_backend", study._storage)
    is_sqlite = isinstance(backend, optuna.storages.RDBStorage) and getattr(getattr(backend, "engine", None), "dialect", None) is not None \
        and backend.engine.dialect.name == "sqlite"
    try:
        import sqlalchemy as sa
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session

        models.TrialModel.__table__  # noqa: B018 (the private models this path needs)
        models.TrialValueModel.value_to_stored_repr  # noqa: B018
    except (ImportError, AttributeError):
        is_sqlite = False
    if not is_sqlite or not trials:
        study.add_trials(trials)
        return None
    import datetime

    def utc(d: datetime.datetime | None) -> datetime.datetime:
        return (d or datetime.datetime.now()).astimezone(datetime.UTC).replace(tzinfo=None)

    for t in trials:
        if not t.state.is_finished() or t.intermediate_values:
            raise ValueError("only finished trials without intermediate values")
    sid = study._study_id
    T = models.TrialModel.__table__
    with _create_scoped_session(backend.scoped_session) as session:
        models.StudyModel.find_or_raise_by_id(sid, session, for_update=True)
        for name, dist in trials[0].distributions.items():
            prev = (session.query(models.TrialParamModel).join(models.TrialModel)
                    .filter(models.TrialModel.study_id == sid, models.TrialParamModel.param_name == name).first())
            if prev is not None:
                optuna.distributions.check_distribution_compatibility(
                    optuna.distributions.json_to_distribution(prev.distribution_json), dist)
        ids = session.execute(sa.insert(T).returning(T.c.trial_id, sort_by_parameter_order=True),
                              [{"study_id": sid, "number": None, "state": t.state, "datetime_start": utc(t.datetime_start),
                                "datetime_complete": utc(t.datetime_complete)} for t in trials]).scalars().all()
        n0 = session.execute(sa.select(sa.func.count(T.c.trial_id)).where(T.c.study_id == sid, T.c.trial_id < ids[0])).scalar_one()
        session.execute(sa.update(T).where(T.c.trial_id == sa.bindparam("tid")).values(number=sa.bindparam("num")),
                        [{"tid": tid, "num": n0 + k} for k, tid in enumerate(ids)])
        values, params, user, system = [], [], [], []
        for tid, t in zip(ids, trials, strict=True):
            for k, v in enumerate(t.values or []):
                stored, kind = models.TrialValueModel.value_to_stored_repr(v)
                values.append({"trial_id": tid, "objective": k, "value": stored, "value_type": kind})
            for name, v in t.params.items():
                dist = t.distributions[name]
                params.append({"trial_id": tid, "param_name": name, "param_value": dist.to_internal_repr(v),
                               "distribution_json": optuna.distributions.distribution_to_json(dist)})
            user += [{"trial_id": tid, "key": k, "value_json": json.dumps(v)} for k, v in t.user_attrs.items()]
            system += [{"trial_id": tid, "key": k, "value_json": json.dumps(v)} for k, v in t.system_attrs.items()]
        for model, rows in ((models.TrialValueModel, values), (models.TrialParamModel, params),
                            (models.TrialUserAttributeModel, user), (models.TrialSystemAttributeModel, system)):
            if rows:
                session.execute(sa.insert(model.__table__), rows)
    return [n0 + k for k in range(len(ids))]
