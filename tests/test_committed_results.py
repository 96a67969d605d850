"""The committed ``results/`` still follow from the code: the committed answers re-scored by today's
parser and metrics give the committed existence figures, and the shipped checkpoints, loaded through
``model.assemble`` on SmolLM2, answer committed questions word for word as they did in that run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model.data.answers import parse_yes_no
from model.data.existence_query import parse_existence_question
from model.eval.metrics import existence_report

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
COUNTS = ("tp", "fp", "tn", "fn", "invalid_yes", "invalid_no")


def committed_existence(name: str) -> list[dict]:
    """The existence records of ``results/answers_<name>.json``: question, gt_answer, answer, id."""
    records = json.loads((RESULTS / f"answers_{name}.json").read_text(encoding="utf-8"))
    return [
        r
        for r in records
        if parse_existence_question(r["question"]) is not None and parse_yes_no(r["gt_answer"]) is not None
    ]


def committed_reports() -> dict:
    return json.loads((RESULTS / "results.json").read_text(encoding="utf-8"))["existence"]["reports"]


def committed_answer_models() -> list[str]:
    """Every model whose answers the committed run wrote (the ablations only when their runs existed)."""
    return sorted(name for name in committed_reports() if (RESULTS / f"answers_{name}.json").is_file())


def test_the_committed_run_holds_the_shipped_models():
    assert {"baseline", "distilled"} <= set(committed_answer_models())


@pytest.mark.parametrize("name", committed_answer_models())
def test_committed_answers_rescore_to_the_committed_existence_figures(name):
    records = committed_existence(name)
    report = existence_report(
        [parse_existence_question(r["question"]).cls for r in records],
        [parse_yes_no(r["answer"]) for r in records],
        [parse_yes_no(r["gt_answer"]) for r in records],
    )
    want = committed_reports()[name]
    assert len(records) == want["overall"]["n"]
    assert {k: getattr(report.overall, k) for k in COUNTS} == {k: want["overall"][k] for k in COUNTS}
    assert report.average == pytest.approx(want["overall"]["accuracy"])
    for cls, scores in report.per_class.items():
        assert {k: getattr(scores, k) for k in COUNTS} == {k: want["per_class"][cls][k] for k in COUNTS}, cls


@pytest.mark.slow
def test_shipped_checkpoints_answer_committed_questions_as_before(tmp_path_factory):
    """The committed run's val split, regenerated from its seed; the first key frame's committed
    existence questions asked again through the evaluation's own answering pass."""
    import torch

    from model.assemble import load_bevlm
    from model.data.split import TrainSplit
    from model.data.world.generate import default_config, generate_split
    from model.eval.options import Caps
    from model.eval.qa_eval import BevStore, Query, Section, answer_queries
    from model.lm.llm import SmolLM2Spec, load_llm

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("committed_val")
    # The split the run recorded; runs from before it was recorded used one 20 s scene.
    meta = json.loads((RESULTS / "results.json").read_text())["meta"]
    recorded = meta.get("val_split") or {"scenes": 1, "seconds": 20.0}
    overrides = {k: v for k, v in recorded.items() if k != "split"}
    generate_split(root, default_config("val", **overrides), progress=False)
    split = TrainSplit(root)
    llm = load_llm(SmolLM2Spec())
    for name in ("baseline", "distilled"):
        records = committed_existence(name)
        sample = records[0]["id"].split("_")[1]
        asked = [r for r in records if r["id"].split("_")[1] == sample][:4]
        assert asked, f"no committed existence question on {sample}"
        model = load_bevlm(name, REPO / "checkpoints" / name, llm)
        queries = [Query(sample, r["question"], Caps().yes_no_tokens) for r in asked]
        book = answer_queries(model, BevStore(split), {Section.EXISTENCE: queries})
        assert book.answers(queries) == [r["answer"] for r in asked], name
