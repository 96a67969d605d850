"""The DriveLM-nuScenes format: schema round trips, object tags, image paths, the stats CLI, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from model.data.drivelm import (
    DriveLMFile,
    KeyFrame,
    ObjectInfo,
    ObjectTag,
    QAItem,
    SceneQA,
    dumps_drivelm,
    format_tag,
    iter_qa,
    load_drivelm,
    main,
    parse_tag,
    parse_tags,
    resolve_image_path,
    save_drivelm,
    stats,
)
from model.data.sample import DataError

REPO = Path(__file__).resolve().parents[1]

# Shaped exactly like a released v1_1 file (``json.dump(..., indent=4)``): a traffic element with a
# null Status, all four QA categories, and image paths relative to DriveLM's data folder.
REAL_SNIPPET = """{
    "0a1b2c3d4e5f40718293a4b5c6d7e8f9": {
        "scene_description": "The ego vehicle waits at the intersection, then turns left.",
        "key_frames": {
            "9f8e7d6c5b4a43928170f6e5d4c3b2a1": {
                "key_object_infos": {
                    "<c1,CAM_BACK,1088.3,497.5>": {
                        "Category": "Vehicle",
                        "Status": "Moving",
                        "Visual_description": "Brown SUV.",
                        "2d_bbox": [
                            966.6,
                            403.3,
                            1224.1,
                            591.7
                        ]
                    },
                    "<c2,CAM_FRONT,1043.2,82.2>": {
                        "Category": "Traffic element",
                        "Status": null,
                        "Visual_description": "Green light.",
                        "2d_bbox": [
                            676.4,
                            0.0,
                            1452.6,
                            171.5
                        ]
                    }
                },
                "QA": {
                    "perception": [
                        {
                            "Q": "Are there moving cars to the back right of the ego car?",
                            "A": "Yes.",
                            "C": null,
                            "con_up": null,
                            "con_down": null,
                            "cluster": null,
                            "layer": null
                        },
                        {
                            "Q": "What are the important objects in the current scene?",
                            "A": "The IDs of these objects are <c1,CAM_BACK,1088.3,497.5> and <c2,CAM_FRONT,1043.2,82.2>.",
                            "C": null,
                            "con_up": null,
                            "con_down": null,
                            "cluster": null,
                            "layer": null
                        }
                    ],
                    "prediction": [
                        {
                            "Q": "What is the future state of <c1,CAM_BACK,1088.3,497.5>?",
                            "A": "Turn left.",
                            "C": null,
                            "con_up": null,
                            "con_down": null,
                            "cluster": null,
                            "layer": null
                        }
                    ],
                    "planning": [
                        {
                            "Q": "In this scenario, what are safe actions to take for the ego vehicle?",
                            "A": "Keep going at the same speed, decelerate gradually without braking.",
                            "C": null,
                            "con_up": null,
                            "con_down": null,
                            "cluster": null,
                            "layer": null
                        }
                    ],
                    "behavior": [
                        {
                            "Q": "Predict the behavior of the ego vehicle.",
                            "A": "The ego vehicle is going straight. The ego vehicle is driving fast.",
                            "C": null,
                            "con_up": null,
                            "con_down": null,
                            "cluster": null,
                            "layer": null
                        }
                    ]
                },
                "image_paths": {
                    "CAM_FRONT": "../nuscenes/samples/CAM_FRONT/n008-2018-09-18-13-10-39-0400__CAM_FRONT__1537291010612404.jpg",
                    "CAM_FRONT_LEFT": "../nuscenes/samples/CAM_FRONT_LEFT/n008-2018-09-18-13-10-39-0400__CAM_FRONT_LEFT__1537291010604799.jpg",
                    "CAM_FRONT_RIGHT": "../nuscenes/samples/CAM_FRONT_RIGHT/n008-2018-09-18-13-10-39-0400__CAM_FRONT_RIGHT__1537291010620482.jpg",
                    "CAM_BACK": "../nuscenes/samples/CAM_BACK/n008-2018-09-18-13-10-39-0400__CAM_BACK__1537291010637558.jpg",
                    "CAM_BACK_LEFT": "../nuscenes/samples/CAM_BACK_LEFT/n008-2018-09-18-13-10-39-0400__CAM_BACK_LEFT__1537291010647405.jpg",
                    "CAM_BACK_RIGHT": "../nuscenes/samples/CAM_BACK_RIGHT/n008-2018-09-18-13-10-39-0400__CAM_BACK_RIGHT__1537291010628113.jpg"
                }
            }
        }
    }
}"""  # noqa: E501

# Shaped like the challenge's test files: no scene_description, no key_object_infos, a "tag" per QA
# item, a QA item without "A", an empty category and one category missing.
CHALLENGE_SNIPPET = {
    "scene0": {
        "key_frames": {
            "frame0": {
                "QA": {
                    "perception": [
                        {
                            "Q": "What is the moving status of object <c1,CAM_BACK,1088.3,497.5>?",
                            "A": "D",
                            "C": None,
                            "con_up": None,
                            "con_down": None,
                            "cluster": None,
                            "layer": None,
                            "tag": [0],
                        },
                        {"Q": "Predict nothing.", "tag": [2]},
                    ],
                    "prediction": [],
                    "behavior": [{"Q": "Predict the behavior of the ego vehicle.", "A": "B", "tag": [0]}],
                },
                "image_paths": {"CAM_FRONT": "../nuscenes/samples/CAM_FRONT/x.jpg"},
            }
        },
        "note": "an unknown scene key",
    }
}


def _write(tmp_path: Path, text: str | bytes, name: str = "qa.json") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def _small_file() -> DriveLMFile:
    frame = KeyFrame(
        key_object_infos={
            "<c1,CAM_FRONT,812.0,460.5>": ObjectInfo(
                "Vehicle", "Moving", "White sedan.", (700.0, 400.0, 924.0, 521.0)
            )
        },
        qa={
            "perception": (QAItem("Are there barriers to the front of the ego car?", "No."),),
            "prediction": (QAItem("What is the future state of <c1,CAM_FRONT,812.0,460.5>?", "Turn left."),),
            "planning": (),
            "behavior": (
                QAItem("Predict the behavior of the ego vehicle.", "The ego vehicle is not moving."),
            ),
        },
        image_paths={"CAM_FRONT": "samples/CAM_FRONT/a.jpg"},
    )
    return DriveLMFile({"scene_a": SceneQA("Ünïcode scene — kept as UTF-8.", {"frame_a": frame})})


# ---------------------------------------------------------------------------------------------
# Round trips


def test_real_file_shape_reads_typed_and_writes_back_byte_identical(tmp_path):
    data = load_drivelm(_write(tmp_path, REAL_SNIPPET))
    scene = data.scenes["0a1b2c3d4e5f40718293a4b5c6d7e8f9"]
    assert scene.scene_description.startswith("The ego vehicle waits")
    frame = scene.key_frames["9f8e7d6c5b4a43928170f6e5d4c3b2a1"]
    light = frame.key_object_infos["<c2,CAM_FRONT,1043.2,82.2>"]
    assert light.status is None and light.category == "Traffic element"
    assert light.bbox_2d == (676.4, 0.0, 1452.6, 171.5)
    assert frame.items("perception")[0].answer == "Yes."
    assert frame.items("planning")[0].c is None
    assert frame.tags() == [ObjectTag(1, "CAM_BACK", 1088.3, 497.5), ObjectTag(2, "CAM_FRONT", 1043.2, 82.2)]
    assert dumps_drivelm(data) == REAL_SNIPPET


def test_challenge_file_shape_is_value_stable_with_key_order_kept(tmp_path):
    source = _write(tmp_path, json.dumps(CHALLENGE_SNIPPET, indent=4))
    data = load_drivelm(source)
    frame = data.scenes["scene0"].key_frames["frame0"]
    assert frame.key_object_infos == {} and "key_object_infos" in frame.absent
    assert frame.items("perception")[0].extras == {"tag": [0]}
    assert frame.items("perception")[1].answer is None
    assert frame.items("planning") == () and frame.items("prediction") == ()
    assert data.scenes["scene0"].scene_description is None

    out = tmp_path / "out.json"
    save_drivelm(data, out)
    written = json.loads(out.read_text(encoding="utf-8"))
    assert written == CHALLENGE_SNIPPET
    qa_written = written["scene0"]["key_frames"]["frame0"]["QA"]
    assert list(qa_written) == ["perception", "prediction", "behavior"]
    assert list(qa_written["perception"][0]) == [
        "Q",
        "A",
        "C",
        "con_up",
        "con_down",
        "cluster",
        "layer",
        "tag",
    ]
    assert list(qa_written["perception"][1]) == ["Q", "tag"]
    assert list(written["scene0"]) == ["key_frames", "note"]


def test_files_this_project_writes_round_trip_byte_stable(tmp_path):
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    save_drivelm(_small_file(), first)
    reloaded = load_drivelm(first)
    assert reloaded == _small_file()
    save_drivelm(reloaded, second)
    assert first.read_bytes() == second.read_bytes()
    document = json.loads(first.read_text(encoding="utf-8"))
    frame = document["scene_a"]["key_frames"]["frame_a"]
    assert list(frame) == ["key_object_infos", "QA", "image_paths"]
    assert list(document["scene_a"]) == ["scene_description", "key_frames"]
    assert list(frame["key_object_infos"]["<c1,CAM_FRONT,812.0,460.5>"]) == [
        "Category",
        "Status",
        "Visual_description",
        "2d_bbox",
    ]
    assert "Ünïcode" in first.read_text(encoding="utf-8")


def test_save_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "sub" / "qa.json"
    save_drivelm(_small_file(), path)
    save_drivelm(DriveLMFile({}), path)
    assert json.loads(path.read_text()) == {}
    assert [p.name for p in path.parent.iterdir()] == ["qa.json"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600


def test_iter_qa_counts_like_drivelm_evaluation(tmp_path):
    data = load_drivelm(_write(tmp_path, REAL_SNIPPET))
    records = list(iter_qa(data))
    assert [r.category for r in records] == ["perception", "perception", "prediction", "planning", "behavior"]
    assert [r.eval_index for r in records] == [0, 1, 2, 3, 4]
    assert records[4].eval_id == "0a1b2c3d4e5f40718293a4b5c6d7e8f9_9f8e7d6c5b4a43928170f6e5d4c3b2a1_4"
    planning = list(iter_qa(data, categories=("planning",)))
    assert len(planning) == 1 and planning[0].eval_index == 3 and planning[0].index == 0
    assert stats(data) == {
        "scenes": 1,
        "key_frames": 1,
        "key_objects": 2,
        "qa": {"perception": 2, "prediction": 1, "planning": 1, "behavior": 1, "total": 5},
    }


# ---------------------------------------------------------------------------------------------
# Tags


def test_tags_parse_and_format():
    text = "<c2,CAM_BACK,864.2,468.3> is at the back of <c1,CAM_BACK,1088.3,497.5>."
    assert parse_tags(text) == [
        ObjectTag(2, "CAM_BACK", 864.2, 468.3),
        ObjectTag(1, "CAM_BACK", 1088.3, 497.5),
    ]
    assert parse_tags("No tags here, only <b>markup</b>.") == []
    assert format_tag(1, "CAM_FRONT_LEFT", 231.54, 472.06) == "<c1,CAM_FRONT_LEFT,231.5,472.1>"
    assert str(parse_tag("<c12,CAM_FRONT,0.0,899.9>")) == "<c12,CAM_FRONT,0.0,899.9>"
    assert parse_tag("<c3,CAM_BACK,-2.5,10>") == ObjectTag(3, "CAM_BACK", -2.5, 10.0)


@pytest.mark.parametrize(
    "bad",
    ["<c1,CAM_TOP,1.0,2.0>", "<c1,CAM_FRONT,abc,2.0>", "<c1,CAM_FRONT,1.0>", "<c1,CAM_FRONT,1.0,2.0,3.0>"],
)
def test_malformed_tags_raise(bad):
    with pytest.raises(DataError, match="malformed object tag"):
        parse_tags(f"What is {bad}?")


def test_format_tag_rejects_bad_values():
    with pytest.raises(ValueError):
        format_tag(0, "CAM_FRONT", 1.0, 2.0)
    with pytest.raises(ValueError):
        format_tag(1, "LIDAR_TOP", 1.0, 2.0)
    with pytest.raises(ValueError):
        format_tag(1, "CAM_FRONT", float("nan"), 2.0)


# ---------------------------------------------------------------------------------------------
# Image paths


@pytest.mark.parametrize(
    "path",
    [
        "../nuscenes/samples/CAM_FRONT/x.jpg",
        "samples/CAM_FRONT/x.jpg",
        "/mnt/somewhere/nuscenes/samples/CAM_FRONT/x.jpg",
        "samples/CAM_BACK/../CAM_FRONT/x.jpg",
        "./samples/CAM_FRONT/x.jpg",
    ],
)
def test_resolve_image_path_maps_onto_dataroot(tmp_path, path):
    assert resolve_image_path(tmp_path, path) == tmp_path / "samples" / "CAM_FRONT" / "x.jpg"


def test_resolve_image_path_keeps_other_relative_paths(tmp_path):
    assert resolve_image_path(tmp_path, "images/a.png") == tmp_path / "images" / "a.png"


@pytest.mark.parametrize(
    "path", ["../secret.txt", "samples/../../etc/passwd", "/etc/passwd", "..", "", "samples/\x00/x.jpg"]
)
def test_resolve_image_path_refuses_escapes(tmp_path, path):
    with pytest.raises(DataError):
        resolve_image_path(tmp_path, path)


# ---------------------------------------------------------------------------------------------
# CLI


def test_stats_cli_prints_counts(tmp_path):
    path = _write(tmp_path, REAL_SNIPPET)
    result = subprocess.run(
        [sys.executable, "-m", "model.data.drivelm", "stats", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    counts = json.loads(result.stdout)
    assert counts["scenes"] == 1 and counts["key_frames"] == 1
    assert counts["qa"] == {"perception": 2, "prediction": 1, "planning": 1, "behavior": 1, "total": 5}


def test_stats_cli_reports_bad_files(tmp_path, capsys):
    path = _write(tmp_path, "{not json")
    assert main(["stats", str(path)]) == 1
    err = capsys.readouterr().err
    assert str(path) in err and "malformed JSON" in err


# ---------------------------------------------------------------------------------------------
# Errors


def _document_with(mutate) -> str:
    document = json.loads(REAL_SNIPPET)
    mutate(document["0a1b2c3d4e5f40718293a4b5c6d7e8f9"]["key_frames"]["9f8e7d6c5b4a43928170f6e5d4c3b2a1"])
    return json.dumps(document)


def _set_q(frame):
    frame["QA"]["perception"][1]["Q"] = 7


def _drop_q(frame):
    del frame["QA"]["prediction"][0]["Q"]


def _bad_tag(frame):
    frame["key_object_infos"]["<c9,CAM_FRONT,1.0>"] = frame["key_object_infos"].pop(
        "<c1,CAM_BACK,1088.3,497.5>"
    )


def _bad_bbox(frame):
    frame["key_object_infos"]["<c1,CAM_BACK,1088.3,497.5>"]["2d_bbox"] = [1.0, 2.0, 3.0]


def _bad_status(frame):
    frame["key_object_infos"]["<c1,CAM_BACK,1088.3,497.5>"]["Status"] = 3


def _qa_not_list(frame):
    frame["QA"]["planning"] = {"Q": "x"}


def _no_qa(frame):
    del frame["QA"]


def _bad_image_path(frame):
    frame["image_paths"]["CAM_FRONT"] = None


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (_set_q, "QA perception[1]: 'Q' must be a string, got int"),
        (_drop_q, "QA prediction[0]: QA item has no 'Q'"),
        (_bad_tag, "malformed object tag"),
        (_bad_bbox, "'2d_bbox' must be 4 finite numbers"),
        (_bad_status, "'Status' must be a string or null"),
        (_qa_not_list, "QA 'planning' must be a list"),
        (_no_qa, "key frame has no 'QA'"),
        (_bad_image_path, "image_paths['CAM_FRONT'] must be a string"),
    ],
)
def test_bad_records_name_file_scene_and_frame(tmp_path, mutate, message):
    path = _write(tmp_path, _document_with(mutate))
    with pytest.raises(DataError) as info:
        load_drivelm(path)
    text = str(info.value)
    assert text.startswith(
        f"{path}: scene 0a1b2c3d4e5f40718293a4b5c6d7e8f9: key frame 9f8e7d6c5b4a43928170f6e5d4c3b2a1"
    )
    assert message in text


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ('{\n  "a": [1,\n}', "malformed JSON at line 3"),
        (b'{"scene": {"key_frames": {}, "scene_description": "caf\xe9"}}', "not UTF-8"),
        ("[]", "the top level must be a JSON object, got list"),
        ('{"s": {"scene_description": "x"}}', "scene s: scene has no 'key_frames'"),
        ('{"s": {"key_frames": []}}', "'key_frames' must be a JSON object, got list"),
    ],
)
def test_bad_files_raise_data_error(tmp_path, content, message):
    path = _write(tmp_path, content)
    with pytest.raises(DataError, match=message) as info:
        load_drivelm(path)
    assert str(path) in str(info.value)


def test_missing_file_raises_data_error(tmp_path):
    with pytest.raises(DataError, match="cannot read"):
        load_drivelm(tmp_path / "nope.json")
