"""``python -m model.eval --quick`` end to end (real SmolLM2 and the shipped checkpoints on a tiny
generated split), and the evaluation glue it is built from, by hand."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

from model.assemble import build_bevlm, load_bevlm
from model.data.drivelm import DriveLMFile, KeyFrame, QAItem, SceneQA, iter_qa, load_drivelm
from model.data.split import TrainSplit
from model.drive.planning import SCENARIO_TYPES, ClosedLoopRun, summarize_over_seeds
from model.eval.__main__ import main
from model.eval.language import load_drivelm_predictions
from model.eval.options import Caps
from model.eval.qa_eval import (
    BevStore,
    Query,
    Section,
    answer_queries,
    drivelm_test_subset,
    is_bare_yes_no,
    select_open_ended,
    stratified_sample,
)
from model.eval.results_json import PIPELINE_FILE, numbers, pipeline_wall_s
from model.eval.rows import downsampling_rows, ego3d_rows, existence_rows, table4_rows, vqa_rows
from model.eval.run import EvalError, checkpoint_problem, write_results
from model.eval.sections import (
    ClosedLoopSection,
    DetectionSection,
    DriveLMSection,
    Ego3DSection,
    ExistenceSection,
    LanguageSection,
    OpenLoopSection,
    PointingSection,
    QaResult,
    QaSelection,
    Sections,
)
from model.eval.tables import PAPER_CLAIMS, check_claims
from model.lm.checkpoint import save_checkpoint
from model.lm.llm import TinySpec, load_llm
from model.train.config import tiny_preset

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "checkpoints"
TABLE_TITLES = (
    "Object existence per class (Table 1)",
    "Object existence, binary scores (Table 2)",
    "Open-ended answers",
    "Cross-view spatial reasoning (Table 3, Ego3D style)",
    "Open-loop and closed-loop planning (Table 4)",
    "Ablation: BEV token downsampling",
    "Ablation: distillation VQA subsets",
)


# ---------------------------------------------------------------------------------------------
# The quick run


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> tuple[Path, Path, Path]:
    """(results, quick data cache, ablations folder holding nothing) of one --quick run."""
    if not (SHIPPED / "baseline").is_dir() or not (SHIPPED / "distilled").is_dir():
        pytest.skip("the shipped checkpoints are not in this checkout")
    root = tmp_path_factory.mktemp("eval")
    out, cache, ablations = root / "results", root / "cache", root / "no-ablations"
    args = ["--quick", "--checkpoints", str(SHIPPED), "--ablations", str(ablations)]
    assert main([*args, "--out", str(out), "--data-cache", str(cache)]) == 0
    return out, cache, ablations


def _sections(tables_md: str) -> dict[str, str]:
    parts = tables_md.split("\n### ")[1:]
    return {part.splitlines()[0]: part for part in parts}


def _our_rows(section: str) -> list[list[str]]:
    rows = [line for line in section.splitlines() if line.startswith("| ") and not line.startswith("| Model")]
    return [[c.strip() for c in row.strip("|").split("|")] for row in rows if not row.startswith("| *paper")]


@pytest.mark.slow
def test_quick_writes_every_file(quick):
    out, _, _ = quick
    for name in ("README.md", "tables.md", "results.json", "drivelm_test.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    meta = json.loads((out / "results.json").read_text())["meta"]
    # The quick val split as generated: enough to make it again (tests/test_committed_results.py does).
    assert meta["val_split"] == {"split": "val", "scenes": 1, "seed": 2000, "scale": 0.1, "seconds": 4.0}
    for name in ("existence_per_class.png", "l2_vs_horizon.png", "neuroncap_per_type.png"):
        assert (out / "plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    readme = (out / "README.md").read_text()
    assert (
        "| Claim | Table | Paper | This run | Difference, 95 % CI | Verdict |" in readme
        and "(tables.md)" in readme
    )
    # No temporary or previous folder is left beside the results.
    assert sorted(p.name for p in out.parent.iterdir() if p.name.startswith(".")) == []


@pytest.mark.slow
def test_quick_scores_detection_with_the_devkit(quick):
    out, cache, _ = quick
    detection = json.loads((out / "results.json").read_text())["detection"]
    gt = detection["ground_truth_as_prediction"]
    present = [c for c, ap in gt["class_ap"].items() if ap > 0]
    assert present and all(gt["class_ap"][c] == pytest.approx(1.0) for c in present)
    assert gt["mAP"] == pytest.approx(len(present) / 10)  # the devkit averages over all ten classes
    val_tokens = {item.token for item in TrainSplit(cache / "val").items}
    for name in ("baseline", "distilled"):
        assert 0.0 <= detection["models"][name]["mAP"] <= 1.0
        submission = json.loads((out / f"detection_{name}.json").read_text())
        assert set(submission["results"]) == val_tokens  # every key frame, as the devkit requires
        boxes = [b for bs in submission["results"].values() for b in bs]
        assert boxes and {"translation", "size", "rotation", "velocity", "attribute_name"} <= set(boxes[0])
    assert "### Detection (nuScenes metrics)" in (out / "tables.md").read_text()
    headline = json.loads((out / "results.json").read_text())["headline"]
    assert set(headline["detection_map"]) == {"baseline", "distilled"}
    assert headline["detection_map"]["distilled"] == detection["models"]["distilled"]["mAP"]
    assert {"baseline", "distilled", "majority", "probe", "detection_rule"} <= set(headline["existence_avg"])
    for name in ("baseline", "distilled"):
        pointing = json.loads((out / "results.json").read_text())["pointing"]
        assert set(pointing["models"][name]) == {"mean", "rollout", "relevancy", "tam"}
        for scores in pointing["models"][name].values():
            assert scores["yes_questions"] >= 0 and "opposite_pairs" in scores
        assert pointing["default_method"] in pointing["models"][name]
        # The knock-outs score the default method's maps only: the one the headline and the viewer read.
        assert set(pointing["faithful_share"][name]) - {"null_reasons"} == {pointing["default_method"]}
    assert "### Where the answers looked (pointing game)" in (out / "tables.md").read_text()
    lo, hi = headline["existence_ci_vs_majority"]["distilled"]
    assert lo <= headline["existence_avg"]["distilled"] - headline["existence_avg"]["majority"] <= hi


@pytest.mark.slow
def test_quick_tables_have_their_rows(quick):
    out, _, _ = quick
    sections = _sections((out / "tables.md").read_text())
    assert set(TABLE_TITLES) <= set(sections)
    expected_rows = {
        TABLE_TITLES[0]: 7,  # majority, probe, detection, occupancy, baseline, distilled, image tokens
        TABLE_TITLES[1]: 7,
        TABLE_TITLES[2]: 2,  # baseline, distilled (image tokens not run)
        TABLE_TITLES[3]: 3,
        TABLE_TITLES[4]: 3,
        TABLE_TITLES[5]: 5,
        TABLE_TITLES[6]: 4,
    }
    for title, count in expected_rows.items():
        rows = _our_rows(sections[title])
        assert len(rows) == count, (title, rows)
    # The models that ran have numbers in every table they belong to.
    t1 = {row[0]: row for row in _our_rows(sections[TABLE_TITLES[0]])}
    assert t1["SmolLM2-135M, B (baseline encoder)"][11] != ""  # Avg.
    t4 = {row[0]: row for row in _our_rows(sections[TABLE_TITLES[4]])}
    assert t4["Baseline BEV"][1] != "" and t4["Baseline BEV"][8] != ""  # L2@1s and NeuroNCAP score


def _check_nulls(node, where: str = "results") -> None:
    """Every number finite; every null (or null inside a list) explained in its dict's null_reasons."""
    if isinstance(node, dict):
        reasons = node.get("null_reasons", {})
        for key, value in node.items():
            explained = isinstance(reasons.get(key), str) and reasons[key]
            if value is None or (isinstance(value, list) and any(v is None for v in value)):
                assert explained, f"{where}.{key} is null without a reason"
            _check_nulls(value, f"{where}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            _check_nulls(value, f"{where}[{i}]")
    elif isinstance(node, float):
        assert math.isfinite(node), where


@pytest.mark.slow
def test_quick_json_numbers_are_finite_or_explained(quick):
    out, _, _ = quick

    def refuse(constant: str):
        raise AssertionError(f"results.json holds {constant}")

    document = json.loads((out / "results.json").read_text(), parse_constant=refuse)
    _check_nulls(document)
    assert document["settings"]["quick"] is True
    assert document["settings"]["caps"]["max_existence"] == Caps.quick().max_existence
    assert "baseline" in document["closed_loop"]["models"]
    assert set(document["open_loop"]) == {"baseline", "distilled"}
    assert {c["text"] for c in document["claims"]} == {c.text for c in PAPER_CLAIMS}
    claims = {c["text"]: c for c in document["claims"]}
    # Paired intervals come from per-item values: existence questions, closed-loop runs, plans.
    for text in (
        "BEV tokens beat the majority class (Avg.)",
        "The distilled encoder lowers the open-loop L2 (Avg.)",
    ):
        lo, hi = claims[text]["difference_ci95"]
        ours = claims[text]["ours"]
        assert lo <= ours[0] - ours[1] + 1e-9 and ours[0] - ours[1] <= hi + 1e-9, text
    assert claims["Distillation lowers the mean impact speed"]["difference_ci95"] is None  # not a paired mean


@pytest.mark.slow
def test_quick_predictions_follow_drivelm_format(quick):
    out, _, _ = quick
    test_ids = [r.eval_id for r in iter_qa(load_drivelm(out / "drivelm_test.json"))]
    assert test_ids
    for model in ("baseline", "distilled"):
        raw = json.loads((out / f"drivelm_predictions_{model}.json").read_text())
        assert isinstance(raw, list)
        assert all(set(entry) == {"id", "question", "gt_answer", "answer"} for entry in raw)
        predictions = load_drivelm_predictions(out / f"drivelm_predictions_{model}.json")
        assert [p.id for p in predictions] == test_ids
        answers = load_drivelm_predictions(out / f"answers_{model}.json")
        assert len(answers) == Caps.quick().max_existence + Caps.quick().max_open_ended


@pytest.mark.slow
def test_quick_missing_ablations_give_not_run_rows(quick):
    out, _, ablations = quick
    tables = (out / "tables.md").read_text()
    for name in ("rand_aux_plan", "image_tokens", "downsample_conv", "vqa_behavior_planning_plan"):
        assert f"not run: no checkpoint at {ablations / name}" in tables, name
    rows = {row[0]: row for row in _our_rows(_sections(tables)[TABLE_TITLES[4]])}
    rand_aux = next(label for label in rows if label.startswith("Rand. aux. head"))
    assert all(cell == "" for cell in rows[rand_aux][1:]), rows[rand_aux]  # no fabricated numbers
    document = json.loads((out / "results.json").read_text())
    assert "baseline" not in document["not_run"]["qa"] and "distilled" not in document["not_run"]["qa"]
    assert "rand_aux_plan" not in document["open_loop"]


# ---------------------------------------------------------------------------------------------
# The glue, by hand


def test_stratified_sample_takes_groups_in_turn_and_keeps_order():
    items = ["a1", "a2", "a3", "b1", "c1", "c2"]
    picked = stratified_sample(items, lambda s: s[0], 3, "seed")
    assert sorted(s[0] for s in picked) == ["a", "b", "c"]  # one per group before any second
    assert picked == sorted(picked, key=items.index)  # original order
    assert stratified_sample(items, lambda s: s[0], 3, "seed") == picked  # seeded
    assert stratified_sample(items, lambda s: s[0], 10, "seed") == items
    assert len(stratified_sample(items, lambda s: s[0], 5, "other")) == 5
    with pytest.raises(ValueError):
        stratified_sample(items, lambda s: s[0], -1, "seed")


def _qa(question: str, answer: str, tag: int | None = None) -> QAItem:
    return QAItem(question, answer, extras={} if tag is None else {"tag": [tag]})


def _file(frames: dict[str, dict[str, tuple[QAItem, ...]]]) -> DriveLMFile:
    key_frames = {token: KeyFrame(key_object_infos={}, qa=qa, image_paths={}) for token, qa in frames.items()}
    return DriveLMFile({"scene": SceneQA("a scene", key_frames)})


def test_open_ended_leaves_out_existence_and_bare_yes_no():
    data = _file(
        {
            "f0": {
                "perception": (
                    _qa("Are there moving cars to the front of the ego car?", "Yes."),
                    _qa("What are objects to the front of the ego car?", "Two cars."),
                ),
                "prediction": (_qa("Is <c1,CAM_FRONT,1.0,2.0> a traffic sign?", "No."),),
                "planning": (_qa("What actions could the ego vehicle take?", "No, brake gently."),),
                "behavior": (),
            },
            "f1": {"perception": (_qa("What are objects to the back of the ego car?", "None."),)},
        }
    )
    picked = select_open_ended(data, frozenset({"f0"}), 10, 0)
    assert [(q.category, q.answer) for q in picked] == [
        ("perception", "Two cars."),
        ("planning", "No, brake gently."),
    ]
    assert picked[0].eval_id == "scene_f0_1"  # the full file's DriveLM id
    assert is_bare_yes_no(" yes. ") and not is_bare_yes_no("Yes, two.")


def _tagged_frame() -> dict[str, tuple[QAItem, ...]]:
    # Shaped like challenge_test_file's input: its rules pick and tag these QA.
    return {
        "perception": (
            _qa("What are the important objects in the current scene?", "A car."),
            _qa("What is the moving status of object <c1,CAM_FRONT,1.0,2.0>?", "Going ahead."),
        ),
        "prediction": (_qa("Is <c1,CAM_FRONT,1.0,2.0> a traffic sign or a road barrier?", "No."),),
        "planning": (
            _qa("What actions could the ego vehicle take based on <c1,CAM_FRONT,1.0,2.0>?", "Brake."),
            _qa("In this scenario, what are safe actions to take for the ego vehicle?", "Keep going."),
        ),
        "behavior": (_qa("Predict the behavior of the ego vehicle.", "Going straight."),),
    }


def test_drivelm_test_subset_drops_gpt_only_qa_and_caps():
    data = _file({"f0": _tagged_frame(), "f1": _tagged_frame()})
    test = drivelm_test_subset(data, frozenset({"f0", "f1"}), max_frames=1, seed=0)
    records = list(iter_qa(test))
    assert len({r.frame_token for r in records}) == 1
    # Perception tag 2 and the moving status tag 0; without key objects the prediction QA meets both
    # the tag-3 and the yes/no tag-0 rule (the official script takes it twice); behavior tag 0. The
    # two planning QA (tag 1, read by the GPT score only) are gone.
    assert [(r.category, r.item.extras["tag"]) for r in records] == [
        ("perception", [2]),
        ("perception", [0]),
        ("prediction", [3]),
        ("prediction", [0]),
        ("behavior", [0]),
    ]
    capped = drivelm_test_subset(data, frozenset({"f0"}), max_frames=5, seed=0, max_qa_per_frame=2)
    assert [r.item.extras["tag"] for r in iter_qa(capped)] == [[2], [0]]
    assert drivelm_test_subset(data, frozenset(), max_frames=5, seed=0).scenes == {}


def test_numbers_keep_finite_values_and_explain_nulls():
    out = numbers({"a": 1.5, "b": math.nan, "c": None, "d": 3}, {"b": "no items"})
    assert out["a"] == 1.5 and out["d"] == 3 and out["b"] is None and out["c"] is None
    assert out["null_reasons"]["b"] == "no items" and out["null_reasons"]["c"]
    assert "null_reasons" not in numbers({"a": 0.0})


def test_pipeline_wall_time_is_read_beside_the_distilled_weights(tmp_path):
    assert pipeline_wall_s(tmp_path) is None  # no record: the headline's train_wall_s stays null
    (tmp_path / "distilled").mkdir()
    (tmp_path / "distilled" / PIPELINE_FILE).write_text("{broken")
    assert pipeline_wall_s(tmp_path) is None
    (tmp_path / "distilled" / PIPELINE_FILE).write_text(json.dumps({"wall_s": 6543.2, "sittings": 2}))
    assert pipeline_wall_s(tmp_path) == 6543.2


def test_checkpoint_problem_names_the_directory(tmp_path):
    assert checkpoint_problem(tmp_path / "none") == f"not run: no checkpoint at {tmp_path / 'none'}"
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text("{}")
    (tmp_path / "run" / "model.safetensors").write_bytes(b"")
    (tmp_path / "run" / "train_state").mkdir()
    assert "has not finished" in checkpoint_problem(tmp_path / "run")
    (tmp_path / "run" / "train_state").rmdir()
    assert checkpoint_problem(tmp_path / "run") is None


def test_write_results_is_all_or_nothing(tmp_path):
    out = tmp_path / "results"

    def first(tmp: Path) -> None:
        (tmp / "results.json").write_text("{}")
        (tmp / "tables.md").write_text("one")

    write_results(out, first)
    assert (out / "tables.md").read_text() == "one"

    def crash(tmp: Path) -> None:
        (tmp / "results.json").write_text("{}")
        raise RuntimeError("died half way")

    with pytest.raises(RuntimeError, match="half way"):
        write_results(out, crash)
    assert (out / "tables.md").read_text() == "one"  # the previous results are untouched
    assert [p.name for p in tmp_path.iterdir()] == ["results"]
    other = tmp_path / "not-results"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(EvalError, match="refusing"):
        write_results(other, first)
    empty = tmp_path / "empty"  # an empty folder is safe to fill
    empty.mkdir()
    write_results(empty, first)
    assert (empty / "tables.md").read_text() == "one"


def _empty_sections() -> Sections:
    selection = QaSelection([], [], DriveLMFile({}), [])
    qa = QaResult(selection, {}, {}, {}, None, {}, "SmolLM2-135M-Instruct")
    return Sections(
        qa=qa,
        existence=ExistenceSection([], {}, {}, {}),
        language=LanguageSection([], {}, {}, meteor=False),
        drivelm=DriveLMSection(DriveLMFile({}), {}, {}),
        ego3d=Ego3DSection([], {}, {}),
        detection=DetectionSection("none", {}, None, {}, {}),
        pointing=PointingSection({}, {}),
        open_loop=OpenLoopSection({}, {}, {}, {}, {}),
        closed_loop=ClosedLoopSection({}, {}, {}, {}),
        projector_note="",
        val_existence=None,  # type: ignore[arg-type]  # only the notes read it
        frames=0,
    )


def test_closed_loop_claims_pair_runs_by_scenario_and_seed():
    def runs(impact: float | None) -> list[ClosedLoopRun]:
        return [
            ClosedLoopRun(kind, f"{kind}-{v}", seed, impact if kind == "frontal" else None, 10.0)
            for kind in SCENARIO_TYPES
            for v in range(2)
            for seed in range(3)
        ]

    by_model = {"baseline": runs(8.0), "distilled": runs(2.0)}  # distilled hits the frontal car slower
    s = dataclasses.replace(
        _empty_sections(),
        closed_loop=ClosedLoopSection(
            {name: summarize_over_seeds(r) for name, r in by_model.items()}, by_model, {}, {}
        ),
    )
    checked = {c.claim.text: c for c in check_claims("table4", table4_rows(s))}
    raises = checked["The distilled encoder raises the NeuroNCAP score"]
    frontal = 4 * (1 - 2 / 10) - 4 * (1 - 8 / 10)  # score gain on each frontal run
    assert raises.ours[0] - raises.ours[1] == pytest.approx(frontal / 3)  # one type of three
    lo, hi = raises.difference_ci
    # The interval resamples the six variants, not the 18 runs (a variant's seeds share its layout):
    # some resamples hold neither frontal variant, so the gain is not settled on this little evidence.
    assert lo == 0.0 and frontal / 3 <= hi <= frontal and raises.agrees and raises.settled is False
    assert checked["A random auxiliary VQA head lowers the NeuroNCAP score"].difference_ci is None  # not run


def test_every_claim_has_rows_of_ours_on_both_sides():
    """A claim can only be checked if the tables feed both of its paper rows, even when not run."""
    s = _empty_sections()
    rows = {
        "table1": existence_rows(s, "table1"),
        "table2": existence_rows(s, "table2"),
        "table3": ego3d_rows(s),
        "table4": table4_rows(s),
        "downsampling": downsampling_rows(s),
        "vqa_ablation": vqa_rows(s),
    }
    for claim in PAPER_CLAIMS:
        mirrored = {row.paper for row in rows[claim.table]}
        assert {claim.a, claim.b} <= mirrored, claim.text
        # With nothing run, no row carries a number.
        assert all(not row.values for row in rows[claim.table])


def test_answer_queries_prefills_once_per_sample_and_matches_direct_answers(tmp_path_factory):
    root = tmp_path_factory.mktemp("split")
    from model.data.world.__main__ import main as generate_main

    args = ["--out", str(root), "--split", "val", "--scenes", "1", "--seconds", "1", "--scale", "0.1"]
    assert generate_main([*args, "--workers", "1", "--quiet"]) == 0
    split = TrainSplit(root)
    llm = load_llm(TinySpec())
    config = tiny_preset().model
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        saved = build_bevlm(config, llm)
    save_checkpoint(root / "ckpt", saved.trainable_modules(), config={"model": config}, llm=llm)
    vm = load_bevlm("m", root / "ckpt", llm)
    calls: list[int] = []
    real_prefill = vm.model.prefill

    def counting_prefill(tokens):
        calls.append(1)
        return real_prefill(tokens)

    vm.model.prefill = counting_prefill  # the real prefill, counted
    a, b = split.items[0].token, split.items[1].token
    shared = Query(a, "What is in front?", 3)
    queries = {
        Section.EXISTENCE: [shared, Query(b, "Is it raining?", 2)],
        Section.OPEN_ENDED: [Query(a, "What is behind?", 4), shared],
    }
    store = BevStore(split)
    book = answer_queries(vm, store, queries)
    assert len(calls) == 2 and book.samples == 2  # one prefill per sample, the shared query once
    assert set(book.texts) == {shared, Query(b, "Is it raining?", 2), Query(a, "What is behind?", 4)}
    with torch.no_grad():
        prefix = real_prefill(vm.model.tokens(store.bev(vm, a)))
        direct = vm.model.answer(prefix, "What is behind?", max_new_tokens=4, capture_attention=False)
    assert book.texts[Query(a, "What is behind?", 4)] == direct.text
    # Another pass with the same encoder reuses the stored BEV: the encoder does not run again.
    encoded = dict(store.encode_s)
    answer_queries(vm, store, {Section.EGO3D: [Query(b, "Where?", 2)]})
    assert store.encode_s == encoded
