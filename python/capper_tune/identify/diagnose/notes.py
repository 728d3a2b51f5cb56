"""What ``capper-tune diagnose`` leaves in its studies and beside its report: the summary
(:func:`capper_tune.summary.diagnose_doc`) as ``report.html`` and as the note of every
candidate study of the run, each note headed by that study's own candidate and evidence;
the plots attached to the best trial of the study that gave the final model.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import optuna

from capper_tune.publish import publish, share
from capper_tune.summary import diagnose_doc, fmt

__all__ = ["publish_diagnose"]


def _round_of(study: optuna.Study) -> int | None:
    m = re.search(r"-r(\d+)-", study.study_name)
    return int(m.group(1)) if m else None


def _final_study(rep: Mapping[str, Any], studies: Sequence[optuna.Study]) -> optuna.Study | None:
    """The study of the last accepted effect, else the first round's refit of the base."""
    acc = [c for c in rep.get("candidates", []) if c["accepted"]]
    for st in reversed(studies):
        cand = st.user_attrs.get("candidate")
        if acc and cand == acc[-1]["name"] and _round_of(st) == acc[-1]["round"]:
            return st
    return studies[0] if studies else None


def publish_diagnose(rep: Mapping[str, Any], studies: Sequence[optuna.Study], plots: Sequence[Path], *, artifacts: Path,
                     report_path: Path) -> None:
    """``report.html``, the notes and the plots; prints where they went."""
    final = _final_study(rep, studies)
    doc = diagnose_doc(rep)
    if final is None:  # --max-effects 0: no candidate study
        from capper_tune.report_html import write_html

        print(f"wrote page: {write_html(report_path.with_suffix('.html'), doc, plots)}")
        return
    share(final, doc, plots, trial=final.best_trial, artifacts=artifacts, report_path=report_path)
    body = doc.markdown()
    by_key = {(c["round"], c["name"]): c for c in rep.get("candidates", [])}
    for st in studies:
        if st is final:
            continue
        cand, rnd = st.user_attrs.get("candidate"), _round_of(st)
        c = by_key.get((rnd, cand))
        head = (f"**This study:** round {rnd}, candidate `{cand}`: evidence {fmt(c['evidence'])}, dBIC {fmt(c['delta_bic'])}, "
                f"{'accepted' if c['accepted'] else 'not accepted'}." if c else f"**This study:** round {rnd}, `{cand}` (the round's baseline).")
        publish(st, note=head + "\n\n" + body)
    print(f"wrote study notes: {len(studies)} candidate studies of the run")
