"""The paper's claims checked on a run's rows, and their verdicts in words.

The claims themselves and the check (``PAPER_CLAIMS``, ``check_claims``) are in ``tables``; this file
applies them to the rows ``rows`` builds, for results.json (``results_json``) and the README
(``report``).
"""

from __future__ import annotations

from collections.abc import Sequence

from model.eval.qa_eval import Baseline
from model.eval.rows import downsampling_rows, ego3d_rows, existence_rows, table4_rows, vqa_rows
from model.eval.sections import Sections
from model.eval.tables import CheckedClaim, check_claims, existence_values


def all_claims(s: Sections) -> list[CheckedClaim]:
    """Every paper claim, checked on the rows the tables print."""
    majority = s.existence.reports.get(Baseline.MAJORITY.value)
    chance = existence_values(majority) if majority is not None else None  # on the same questions
    return [
        *check_claims("table1", existence_rows(s, "table1"), chance=chance),
        *check_claims("table2", existence_rows(s, "table2"), chance=chance),
        *check_claims("table3", ego3d_rows(s)),
        *check_claims("table4", table4_rows(s)),
        *check_claims("downsampling", downsampling_rows(s), chance=chance),
        *check_claims("vqa_ablation", vqa_rows(s)),
    ]


def verdict(claim: CheckedClaim) -> str:
    return {True: "reproduced", False: "not reproduced", None: "not checked"}[claim.agrees]


def noise_summary(claims: Sequence[CheckedClaim]) -> str:
    """One sentence: how many verdicts have an interval, and how many of those survive it."""
    judged = [c for c in claims if c.settled is not None]
    unsure = [c for c in judged if not c.settled]
    without = sum(1 for c in claims if c.agrees is not None and c.difference_ci is None)
    return (
        f"Of the verdicts, {len(judged)} come with a 95 % interval of the difference and "
        f"{len(unsure)} of those are within noise; {without} have no interval (their values are not "
        "means over paired items)."
    )
