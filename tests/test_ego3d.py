"""Ego3D-Bench style items: reading, writing, validation."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from model.data.ego3d import (
    EGO3D_CATEGORIES,
    NUSCENES_VIEW_ORDER,
    Ego3DItem,
    format_options,
    load_ego3d,
    parse_option,
    save_ego3d,
)
from model.data.sample import DataError

IMAGES = {view: f"nuscenes/{view}/0001.jpg" for view in NUSCENES_VIEW_ORDER}

# Records shaped like the benchmark's (options "A.text", letter answers, numeric answers as strings).
BENCHMARK_RECORDS = [
    {
        "category": "Localization",
        "images": IMAGES,
        "question": "The front-view corresponds to the north direction. Assume orange bus turning at the "
        "corner in the front view is facing north. From the perspective of orange bus turning at the corner "
        "in the front view, where is ego car located?",
        "answer": "B",
        "options": ["A.Front", "B.Back", "C.Right", "D.Left"],
        "source": "nuscenes",
    },
    {
        "category": "Object_Centric_Absolute_Distance",
        "images": IMAGES,
        "question": "How far, in meters, is the white suv in the front right view from the red van in the "
        "front right view?",
        "answer": "13.45",
        "options": None,
        "source": "nuscenes",
    },
    {
        "category": "Object_Centric_Relative_Distance",
        "images": IMAGES,
        "question": "Which one is closer to city bus with sbs transit logo in the back view?",
        "answer": "B",
        "options": ["A.ego car", "B.red van in the front right view"],
        "source": "nuscenes",
        "id": 17,
    },
    {
        "category": "Ego_Centric_Motion_Reasoning",
        "images": IMAGES,
        "question": "Is the white suv in the front view moving towards the ego car?",
        "answer": "no",
        "options": None,
        "source": "nuscenes",
    },
]


def _write(tmp_path: Path, document, name: str = "items.json") -> Path:
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else json.dumps(document), encoding="utf-8")
    return path


def test_benchmark_records_read_and_write_back_value_stable(tmp_path):
    items = load_ego3d(_write(tmp_path, BENCHMARK_RECORDS))
    assert [i.category for i in items] == [r["category"] for r in BENCHMARK_RECORDS]
    assert items[0].answer_text() == "Back"
    assert items[1].answer_text() == "13.45" and items[1].options is None
    assert items[2].answer_text() == "red van in the front right view"
    assert items[2].extras == {"id": 17}
    assert items[0].prompt().endswith("\nA.Front\nB.Back\nC.Right\nD.Left")
    out = tmp_path / "out.json"
    save_ego3d(items, out)
    assert json.loads(out.read_text(encoding="utf-8")) == BENCHMARK_RECORDS


def test_round_trip_json_and_jsonl_with_sample_token(tmp_path):
    item = Ego3DItem(
        category="Object_Centric_Absolute_Distance_MultiChoice",
        images=IMAGES,
        question="How far, in meters, is the white sedan in the front view from the pedestrian in the back "
        "view?",
        answer="C",
        options=format_options(["36 meters", "25 meters", "13 meters", "3 meters"]),
        source="nuscenes",
        sample_token="abc123",
    )
    for name in ("items.json", "items.jsonl"):
        path = tmp_path / name
        save_ego3d([item, item], path)
        assert load_ego3d(path) == [item, item]
        first = path.read_bytes()
        save_ego3d(load_ego3d(path), path)
        assert path.read_bytes() == first
    assert len((tmp_path / "items.jsonl").read_text().splitlines()) == 2
    record = json.loads((tmp_path / "items.json").read_text())[0]
    assert list(record) == ["category", "images", "question", "answer", "options", "source", "sample_token"]


def test_options_helpers():
    assert format_options(["Front", "Back"]) == ("A.Front", "B.Back")
    assert parse_option("A.Front") == ("A", "Front")
    assert parse_option("B. Pedestrian wearing red") == ("B", "Pedestrian wearing red")
    with pytest.raises(DataError):
        parse_option("Front")


def test_numeric_json_answers_read_as_text(tmp_path):
    record = dict(BENCHMARK_RECORDS[1], answer=9.68)
    assert load_ego3d(_write(tmp_path, [record]))[0].answer == "9.68"


def _bad(**changes):
    return dict(BENCHMARK_RECORDS[0], **changes)


@pytest.mark.parametrize(
    ("record", "message"),
    [
        (_bad(category="Counting"), "unknown category"),
        (_bad(answer="E"), "not one of the option letters"),
        (_bad(options=["A.Front", "C.Back"]), "lettered A, B, C"),
        (_bad(options=["Front", "Back"]), "malformed option"),
        (_bad(options=None), "multiple choice and needs options"),
        (_bad(images={}), "'images' must be a non-empty"),
        (_bad(question="  "), "'question' is empty"),
        (_bad(question=3), "'question' must be a string"),
        (dict(BENCHMARK_RECORDS[1], answer="far"), "must be a number of metres"),
        (dict(BENCHMARK_RECORDS[1], answer="-3"), "finite distance >= 0"),
        (dict(BENCHMARK_RECORDS[1], options=["A.3 meters"], answer="A"), "takes no options"),
        (dict(BENCHMARK_RECORDS[3], answer="maybe"), "yes or no"),
        ({k: v for k, v in BENCHMARK_RECORDS[0].items() if k != "source"}, "missing keys ['source']"),
        ("not an object", "must be a JSON object"),
    ],
)
def test_invalid_items_name_file_and_item(tmp_path, record, message):
    path = _write(tmp_path, [BENCHMARK_RECORDS[1], record])
    with pytest.raises(DataError, match=re.escape(message)) as info:
        load_ego3d(path)
    assert str(info.value).startswith(f"{path}: item 1: ")


def test_bad_files(tmp_path):
    with pytest.raises(DataError, match="top level must be a JSON list"):
        load_ego3d(_write(tmp_path, {"category": "Localization"}))
    with pytest.raises(DataError, match="malformed JSON"):
        load_ego3d(_write(tmp_path, "[{"))
    jsonl = _write(tmp_path, json.dumps(BENCHMARK_RECORDS[0]) + "\n\n{oops\n", "items.jsonl")
    with pytest.raises(DataError, match=r"items.jsonl: line 3: malformed JSON"):
        load_ego3d(jsonl)
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"[\xff]")
    with pytest.raises(DataError, match="not UTF-8"):
        load_ego3d(binary)


def test_save_refuses_invalid_items(tmp_path):
    bad = Ego3DItem("Localization", IMAGES, "Where?", "Z", format_options(["Front"]), "nuscenes")
    with pytest.raises(DataError, match="item 0"):
        save_ego3d([bad], tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def test_category_names_cover_the_papers_object_centric_set():
    paper = {
        "Localization",
        "Object_Centric_Absolute_Distance",
        "Object_Centric_Absolute_Distance_MultiChoice",
        "Object_Centric_Relative_Distance",
    }
    assert paper <= set(EGO3D_CATEGORIES) and len(EGO3D_CATEGORIES) == 10
