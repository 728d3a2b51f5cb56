"""The sweep's twin lookup from a stored fit study (``capper_tune.sweep.twin``): the
reference config comes from the study's stored reference when it is current (the lab
folder's bytes and the alignment's sources unchanged), bit for bit what aligning the
campaign again gives; anything else goes through ``run_fit`` and aligns."""

from __future__ import annotations

import shutil

import capper_tune as ct
import numpy as np
import optuna
import pytest
from capper_tune import sweep as sw
from capper_tune.identify import fit as fit_mod
from capper_tune.io.fingerprint import TWIN_REFERENCE, code_digest, lab_digest, reference_digests
from capper_tune.sweep.twin import make_twin

QUIET = {"progress": False, "log": lambda s: None, "diagnose_report": ""}


@pytest.fixture(scope="module")
def lab():
    return ct.load_lab()


@pytest.fixture()
def storage(tmp_path, lab) -> str:
    url = f"sqlite:///{tmp_path / 'capper.db'}"
    fit_mod.run_fit(lab, 6, trials=6, storage=url, progress=False)
    return url


def _counting_run_fit(monkeypatch) -> list[int]:
    calls: list[int] = []
    real = fit_mod.run_fit

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(fit_mod, "run_fit", counting)
    return calls


def test_a_current_stored_reference_is_the_aligned_one_bit_for_bit(lab, storage, monkeypatch):
    study = optuna.load_study(study_name="fit-test-6", storage=storage)
    rec = study.user_attrs[TWIN_REFERENCE]
    assert {k: rec[k] for k in ("lab", "code")} == reference_digests(lab.root)
    calls = _counting_run_fit(monkeypatch)
    fast = sw.fitted_twin(lab, 6, storage=storage, **QUIET)
    assert calls == [], "the stored reference was not used"
    fr = fit_mod.run_fit(lab, 6, trials=6, storage=storage, progress=False)  # aligns again
    slow = make_twin(lab, 6, fr.fitted, {}, reference=fr.reference.config)
    assert fast.base == slow.base == fr.fitted
    for fid in ("averaged", "switching"):
        a, b = fast.config.to_core(fid), slow.config.to_core(fid)
        assert a.keys() == b.keys() and a["params"] == b["params"]
        for k in a.keys() - {"params"}:
            x, y = np.asarray(a[k], dtype=float), np.asarray(b[k], dtype=float)
            assert x.shape == y.shape and np.array_equal(x.view(np.int64), y.view(np.int64)), k
    assert fast.describe() | {"source": ""} == slow.describe() | {"source": ""}
    assert fast.source == "study fit-test-6 (6 trials); base fit only (diagnose report disabled in the spec)"


def test_an_edited_lab_or_record_aligns_again(lab, storage, tmp_path, monkeypatch):
    calls = _counting_run_fit(monkeypatch)
    copy = tmp_path / "lab"
    shutil.copytree(lab.root, copy)
    trace = sorted((copy / "runs").iterdir())[5]
    raw = trace.read_bytes()
    assert lab_digest(copy) == lab_digest(lab.root), "a copy has the same bytes"
    trace.write_bytes(raw + b"\n")  # one more byte: the reference may differ
    assert lab_digest(copy) != lab_digest(lab.root)
    sw.fitted_twin(ct.load_lab(copy), 6, storage=storage, **QUIET)
    assert len(calls) == 1, "a changed lab folder must be aligned again"
    # run_fit stored the reference of the edited folder: the next lookup there is direct
    sw.fitted_twin(ct.load_lab(copy), 6, storage=storage, **QUIET)
    assert len(calls) == 1
    # a record from other code, or none, is not trusted
    study = optuna.load_study(study_name="fit-test-6", storage=storage)
    study.set_user_attr(TWIN_REFERENCE, {**study.user_attrs[TWIN_REFERENCE], "code": "0" * 64})
    sw.fitted_twin(ct.load_lab(copy), 6, storage=storage, **QUIET)
    assert len(calls) == 2
    study.set_user_attr(TWIN_REFERENCE, None)
    sw.fitted_twin(ct.load_lab(copy), 6, storage=storage, **QUIET)
    assert len(calls) == 3


def test_the_digests_follow_bytes_and_sources(tmp_path, monkeypatch):
    a = tmp_path / "a"
    (a / "sub").mkdir(parents=True)
    (a / "sub" / "x.csv").write_bytes(b"1,2\n")
    d0 = lab_digest(a)
    (a / "sub" / "x.csv").write_bytes(b"1,3\n")
    assert lab_digest(a) != d0
    (a / "sub" / "x.csv").write_bytes(b"1,2\n")
    assert lab_digest(a) == d0, "content, not times"
    (a / "sub" / "x.csv").rename(a / "sub" / "y.csv")
    assert lab_digest(a) != d0, "a renamed file"
    assert code_digest("identify", "io") != code_digest("io"), "each subpackage's sources count"
    assert len(code_digest("io")) == 64
    import capper_tune.io.fingerprint as fp

    before = reference_digests(a)
    monkeypatch.setattr(fp, "_versions", lambda dists: "python 3.11; numpy 9.9; scipy 9.9; pandas 9.9")
    after = reference_digests(a)
    assert after["lab"] == before["lab"] and after["code"] != before["code"], "another numpy/scipy/pandas: align again"
