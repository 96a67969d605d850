"""bench/soak.py's latency windows: the run's own windows, with the answers still in flight at the end
counted in the last one."""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from soak import Outcome, Request, windows  # noqa: E402

REQUEST = Request("scene-0000", 1, "baseline", "Is there a car?", "Yes.")


def outcome(finished_s: float, seconds: float) -> Outcome:
    return Outcome(0, REQUEST, finished_s, seconds, answered=True, swapped=False, busy=False, status="")


def test_in_flight_answers_join_the_last_window_instead_of_making_their_own():
    outcomes = [outcome(t, 10.0) for t in (30, 200, 310, 590)] + [outcome(605, 40.0), outcome(640, 41.0)]
    per_window = windows(outcomes, window_s=300, run_s=600)
    assert [(w["from_min"], w["to_min"], w["answers"]) for w in per_window] == [(0, 5, 2), (5, 10, 4)]
    assert per_window[1]["p95_s"] > 10.0  # the slow in-flight answers are in it
    assert windows([], window_s=300, run_s=600)[0]["answers"] == 0
