"""The DriveLM-nuScenes QA format (v1_1 files), read and written exactly as the released files have it.

A file maps scene tokens to scenes::

    {scene_token: {"scene_description": str,
                   "key_frames": {sample_token: {
                       "key_object_infos": {"<c1,CAM_BACK,1088.3,497.5>": {"Category", "Status",
                                            "Visual_description", "2d_bbox": [x1, y1, x2, y2]}},
                       "QA": {"perception": [...], "prediction": [...], "planning": [...], "behavior": [...]},
                       "image_paths": {"CAM_FRONT": "../nuscenes/samples/CAM_FRONT/....jpg", ...}}}}}

Each QA item has the keys Q, A, C, con_up, con_down, cluster, layer (the last five are null for
nuScenes). Key order follows the released files (``challenge/data/train_sample.json`` in
OpenDriveLab/DriveLM), written with ``indent=4``. The released variants differ: the challenge test files
drop ``scene_description`` and ``key_object_infos`` and add a ``tag`` list to each QA item. So keys a
record did not have stay absent when it is written back (``absent``), unknown keys are kept
(``extras``), and only the keys that identify a record (``key_frames``, ``QA``, ``Q``) are required.

In a c-tag ``<cN,CAM,x,y>``, x,y is the centre of the object's 2D box in that camera's pixels.
"""

from __future__ import annotations

import argparse
import json
import math
import posixpath
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model.data.atomic import atomic_write_text
from model.data.sample import CAMERA_NAMES, DataError, is_finite_number

QA_CATEGORIES: tuple[str, ...] = ("perception", "prediction", "planning", "behavior")

# JSON keys in the order the released files write them.
QA_KEYS: tuple[str, ...] = ("Q", "A", "C", "con_up", "con_down", "cluster", "layer")
OBJECT_KEYS: tuple[str, ...] = ("Category", "Status", "Visual_description", "2d_bbox")
FRAME_KEYS: tuple[str, ...] = ("key_object_infos", "QA", "image_paths")
SCENE_KEYS: tuple[str, ...] = ("scene_description", "key_frames")

# ---------------------------------------------------------------------------------------------
# Object tags

# ASCII digits only: re's \d also matches other scripts' digits, which int() and float() accept.
_NUMBER = r"-?[0-9]+(?:\.[0-9]+)?"
_TAG_RE = re.compile(rf"<c([0-9]+),(CAM_[A-Z_]+),({_NUMBER}),({_NUMBER})>")
# Anything that starts like a tag; each candidate must then match _TAG_RE exactly.
_TAG_CANDIDATE_RE = re.compile(r"<c[0-9]+,[^<>]*>")


@dataclass(frozen=True)
class ObjectTag:
    """``<cN,CAM,x,y>``: object N, seen in camera CAM with its 2D box centred at pixel (x, y)."""

    index: int
    camera: str
    x: float
    y: float

    def __str__(self) -> str:
        return format_tag(self.index, self.camera, self.x, self.y)


def format_tag(index: int, camera: str, x: float, y: float) -> str:
    """The released files' spelling, one decimal: ``<c1,CAM_BACK,1088.3,497.5>``."""
    if index < 1:
        raise ValueError(f"object tag index must be >= 1, got {index}")
    if camera not in CAMERA_NAMES:
        raise ValueError(f"object tag camera must be one of {CAMERA_NAMES}, got {camera!r}")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"object tag coordinates must be finite, got ({x}, {y})")
    return f"<c{index},{camera},{x:.1f},{y:.1f}>"


def parse_tag(text: str) -> ObjectTag:
    """Exactly one tag, e.g. a ``key_object_infos`` key; raises ``DataError`` if malformed."""
    match = _TAG_RE.fullmatch(text)
    if match is None or match.group(2) not in CAMERA_NAMES:
        raise DataError(f"malformed object tag {text!r} (expected <cN,CAM_NAME,x,y>)")
    index, x, y = int(match.group(1)), float(match.group(3)), float(match.group(4))
    # What format_tag refuses to write: the tag must survive str() and a write-back.
    if index < 1:
        raise DataError(f"object tag {text!r}: the index must be >= 1")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise DataError(f"object tag {text!r}: coordinates beyond float range")
    return ObjectTag(index, match.group(2), x, y)


def parse_tags(text: str) -> list[ObjectTag]:
    """All tags in a question or answer, in order; a malformed ``<cN,...>`` raises ``DataError``."""
    return [parse_tag(candidate.group(0)) for candidate in _TAG_CANDIDATE_RE.finditer(text)]


# ---------------------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class QAItem:
    """One question with its answer. ``c`` .. ``layer`` are the graph fields (null for nuScenes)."""

    question: str
    answer: str | None
    c: Any = None
    con_up: Any = None
    con_down: Any = None
    cluster: Any = None
    layer: Any = None
    extras: dict[str, Any] = field(default_factory=dict)  # e.g. the challenge files' "tag"
    absent: frozenset[str] = frozenset()  # standard keys the source record did not have


@dataclass(frozen=True)
class ObjectInfo:
    """One entry of ``key_object_infos``."""

    category: str | None  # "Vehicle", "Pedestrian", "Traffic element", ...
    status: str | None  # "Moving", "Stationary", or null (traffic elements)
    visual_description: str | None  # "Brown SUV."
    bbox_2d: tuple[float, float, float, float] | None  # (x1, y1, x2, y2) pixels, origin top-left
    extras: dict[str, Any] = field(default_factory=dict)
    absent: frozenset[str] = frozenset()


@dataclass(frozen=True)
class KeyFrame:
    """One annotated sample. ``qa`` holds exactly the categories the source had (ours: all four)."""

    key_object_infos: dict[str, ObjectInfo]  # keyed by the tag text, as in the file
    qa: dict[str, tuple[QAItem, ...]]
    image_paths: dict[str, str]  # camera name -> path as written (often "../nuscenes/samples/...")
    extras: dict[str, Any] = field(default_factory=dict)
    absent: frozenset[str] = frozenset()

    def items(self, category: str) -> tuple[QAItem, ...]:
        """The QA of one category (empty if the frame has none)."""
        return self.qa.get(category, ())

    def all_qa(self) -> list[tuple[str, QAItem]]:
        """(category, item) of the four standard categories, in the order DriveLM's evaluation counts."""
        return [(category, item) for category in QA_CATEGORIES for item in self.items(category)]

    def tags(self) -> list[ObjectTag]:
        """The key objects' tags, parsed."""
        return [parse_tag(text) for text in self.key_object_infos]


@dataclass(frozen=True)
class SceneQA:
    scene_description: str | None
    key_frames: dict[str, KeyFrame]  # sample token -> frame, in file order
    extras: dict[str, Any] = field(default_factory=dict)
    absent: frozenset[str] = frozenset()


@dataclass(frozen=True)
class DriveLMFile:
    scenes: dict[str, SceneQA]  # scene token -> scene, in file order


@dataclass(frozen=True)
class QARecord:
    """One QA and where it sits; ``eval_index`` counts perception, prediction, planning, behavior."""

    scene_token: str
    frame_token: str
    category: str
    index: int  # within its category
    eval_index: int
    item: QAItem

    @property
    def eval_id(self) -> str:
        """The id DriveLM's ``challenge/evaluation.py`` uses: ``<scene>_<frame>_<i>``."""
        return f"{self.scene_token}_{self.frame_token}_{self.eval_index}"


def iter_qa(data: DriveLMFile, categories: tuple[str, ...] = QA_CATEGORIES) -> Iterator[QARecord]:
    """Every QA of the file in order, restricted to ``categories``."""
    for scene_token, scene in data.scenes.items():
        for frame_token, frame in scene.key_frames.items():
            eval_index = 0
            for category in QA_CATEGORIES:
                for index, item in enumerate(frame.items(category)):
                    if category in categories:
                        yield QARecord(scene_token, frame_token, category, index, eval_index, item)
                    eval_index += 1


def stats(data: DriveLMFile) -> dict[str, Any]:
    """Counts of scenes, key frames, key objects and QA per category."""
    frames = [frame for scene in data.scenes.values() for frame in scene.key_frames.values()]
    qa = {category: sum(len(frame.items(category)) for frame in frames) for category in QA_CATEGORIES}
    qa["total"] = sum(qa.values())
    return {
        "scenes": len(data.scenes),
        "key_frames": len(frames),
        "key_objects": sum(len(frame.key_object_infos) for frame in frames),
        "qa": qa,
    }


# ---------------------------------------------------------------------------------------------
# Image paths


def resolve_image_path(dataroot: Path | str, path: str) -> Path:
    """Map a file's image path onto ``dataroot`` (the nuScenes root holding ``samples/``).

    The released files write ``../nuscenes/samples/CAM_FRONT/x.jpg`` (relative to where DriveLM kept
    its QA files), this project writes ``samples/CAM_FRONT/x.jpg``: whatever comes before the first
    ``samples``/``sweeps`` component is dropped. A path that would leave ``dataroot`` raises ``DataError``.
    The check is lexical, so a ``samples`` folder that is a symlink into another disk still works.
    """
    if not path or "\x00" in path:
        raise DataError(f"image path {path!r} is empty or contains NUL")
    parts = path.replace("\\", "/").split("/")
    anchors = [i for i, part in enumerate(parts) if part in ("samples", "sweeps")]
    relative = "/".join(parts[anchors[0] :]) if anchors else path.replace("\\", "/")
    normalized = posixpath.normpath(relative)
    if posixpath.isabs(normalized) or normalized == ".." or normalized.startswith("../"):
        raise DataError(f"image path {path!r} leaves the dataroot {dataroot}")
    return Path(dataroot) / normalized


# ---------------------------------------------------------------------------------------------
# Reading


def read_text_file(path: Path) -> str:
    """A UTF-8 text file (a BOM is dropped), with errors that name the file."""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataError(f"{path}: cannot read ({e.strerror or e})") from e
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not UTF-8 (byte {e.start}: {raw[e.start : e.start + 1]!r})") from e


def read_json_file(path: Path) -> Any:
    """Parse a UTF-8 JSON file, with errors that name the file (and the line for bad JSON)."""
    return parse_json_text(read_text_file(path), path)


def parse_json_text(text: str, where: Path | str) -> Any:
    """``json.loads`` with every failure a ``DataError`` prefixed by ``where`` (a file, a file's line)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"{where}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from e
    except ValueError as e:  # an integer literal over Python's 4300-digit limit
        raise DataError(f"{where}: unreadable JSON ({e})") from e
    except RecursionError:
        raise DataError(f"{where}: JSON nested too deeply") from None


class _Where:
    """Builds ``file: scene S: key frame F: QA perception[3]`` prefixes for error messages."""

    def __init__(self, *parts: str) -> None:
        self.parts = parts

    def __truediv__(self, part: str) -> _Where:
        return _Where(*self.parts, part)

    def error(self, message: str) -> DataError:
        return DataError(": ".join((*self.parts, message)))


def _type_name(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _expect_dict(value: Any, where: _Where, what: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise where.error(f"{what} must be a JSON object, got {_type_name(value)}")
    return value


def _optional_str(record: dict[str, Any], key: str, where: _Where) -> str | None:
    value = record.get(key)
    if value is not None and not isinstance(value, str):
        raise where.error(f"{key!r} must be a string or null, got {_type_name(value)}")
    return value


def _absent(record: dict[str, Any], keys: tuple[str, ...]) -> frozenset[str]:
    return frozenset(key for key in keys if key not in record)


def _extras(record: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {key: value for key, value in record.items() if key not in keys}


def _parse_qa(value: Any, where: _Where) -> QAItem:
    record = _expect_dict(value, where, "a QA item")
    if "Q" not in record:
        raise where.error("QA item has no 'Q'")
    question = record["Q"]
    if not isinstance(question, str):
        raise where.error(f"'Q' must be a string, got {_type_name(question)}")
    return QAItem(
        question=question,
        answer=_optional_str(record, "A", where),
        c=record.get("C"),
        con_up=record.get("con_up"),
        con_down=record.get("con_down"),
        cluster=record.get("cluster"),
        layer=record.get("layer"),
        extras=_extras(record, QA_KEYS),
        absent=_absent(record, QA_KEYS),
    )


def _parse_bbox(value: Any, where: _Where) -> tuple[float, float, float, float] | None:
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 4 and all(is_finite_number(v) for v in value)):
        raise where.error(f"'2d_bbox' must be 4 finite numbers [x1, y1, x2, y2], got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]), float(value[3]))


def _parse_object(tag: str, value: Any, where: _Where) -> ObjectInfo:
    try:
        parse_tag(tag)
    except DataError as e:
        raise where.error(str(e)) from None
    record = _expect_dict(value, where, "a key object")
    return ObjectInfo(
        category=_optional_str(record, "Category", where),
        status=_optional_str(record, "Status", where),
        visual_description=_optional_str(record, "Visual_description", where),
        bbox_2d=_parse_bbox(record.get("2d_bbox"), where),
        extras=_extras(record, OBJECT_KEYS),
        absent=_absent(record, OBJECT_KEYS),
    )


def _parse_frame(value: Any, where: _Where) -> KeyFrame:
    record = _expect_dict(value, where, "a key frame")
    if "QA" not in record:
        raise where.error("key frame has no 'QA'")
    qa_record = _expect_dict(record["QA"], where, "'QA'")
    qa: dict[str, tuple[QAItem, ...]] = {}
    for category, items in qa_record.items():
        if not isinstance(items, list):
            raise where.error(f"QA {category!r} must be a list, got {_type_name(items)}")
        qa[category] = tuple(_parse_qa(item, where / f"QA {category}[{i}]") for i, item in enumerate(items))
    infos_record = _expect_dict(record.get("key_object_infos", {}), where, "'key_object_infos'")
    infos = {tag: _parse_object(tag, info, where / f"key object {tag}") for tag, info in infos_record.items()}
    paths_record = _expect_dict(record.get("image_paths", {}), where, "'image_paths'")
    for camera, image_path in paths_record.items():
        if not isinstance(image_path, str):
            raise where.error(f"image_paths[{camera!r}] must be a string, got {_type_name(image_path)}")
    return KeyFrame(
        key_object_infos=infos,
        qa=qa,
        image_paths=dict(paths_record),
        extras=_extras(record, FRAME_KEYS),
        absent=_absent(record, FRAME_KEYS),
    )


def _parse_scene(value: Any, where: _Where) -> SceneQA:
    record = _expect_dict(value, where, "a scene")
    if "key_frames" not in record:
        raise where.error("scene has no 'key_frames'")
    frames_record = _expect_dict(record["key_frames"], where, "'key_frames'")
    frames = {
        token: _parse_frame(frame, where / f"key frame {token}") for token, frame in frames_record.items()
    }
    return SceneQA(
        scene_description=_optional_str(record, "scene_description", where),
        key_frames=frames,
        extras=_extras(record, SCENE_KEYS),
        absent=_absent(record, SCENE_KEYS),
    )


def parse_drivelm(document: Any, source: str = "<memory>") -> DriveLMFile:
    """Typed records from an already parsed JSON document; ``source`` names it in errors."""
    where = _Where(source)
    scenes_record = _expect_dict(document, where, "the top level")
    return DriveLMFile(
        {token: _parse_scene(scene, where / f"scene {token}") for token, scene in scenes_record.items()}
    )


def load_drivelm(path: Path | str) -> DriveLMFile:
    """Read a DriveLM-nuScenes JSON file (released v1_0/v1_1 files, challenge files, or ours)."""
    path = Path(path)
    return parse_drivelm(read_json_file(path), str(path))


# ---------------------------------------------------------------------------------------------
# Writing


def _ordered(
    values: dict[str, Any], keys: tuple[str, ...], absent: frozenset[str], extras: dict[str, Any]
) -> dict:
    out = {key: values[key] for key in keys if key not in absent}
    out.update(extras)
    return out


def qa_to_json(item: QAItem) -> dict[str, Any]:
    values = {
        "Q": item.question,
        "A": item.answer,
        "C": item.c,
        "con_up": item.con_up,
        "con_down": item.con_down,
        "cluster": item.cluster,
        "layer": item.layer,
    }
    return _ordered(values, QA_KEYS, item.absent, item.extras)


def _object_to_json(info: ObjectInfo) -> dict[str, Any]:
    values = {
        "Category": info.category,
        "Status": info.status,
        "Visual_description": info.visual_description,
        "2d_bbox": None if info.bbox_2d is None else list(info.bbox_2d),
    }
    return _ordered(values, OBJECT_KEYS, info.absent, info.extras)


def _frame_to_json(frame: KeyFrame) -> dict[str, Any]:
    values = {
        "key_object_infos": {tag: _object_to_json(info) for tag, info in frame.key_object_infos.items()},
        "QA": {category: [qa_to_json(item) for item in items] for category, items in frame.qa.items()},
        "image_paths": dict(frame.image_paths),
    }
    return _ordered(values, FRAME_KEYS, frame.absent, frame.extras)


def scene_to_json(scene: SceneQA) -> dict[str, Any]:
    values = {
        "scene_description": scene.scene_description,
        "key_frames": {token: _frame_to_json(frame) for token, frame in scene.key_frames.items()},
    }
    return _ordered(values, SCENE_KEYS, scene.absent, scene.extras)


def to_json(data: DriveLMFile) -> dict[str, Any]:
    """The JSON document, keys in the released files' order."""
    return {token: scene_to_json(scene) for token, scene in data.scenes.items()}


def json_text(value: Any, indent: int | None) -> str:
    """JSON with non-ASCII kept as UTF-8, except for text holding a lone surrogate (which a file's
    "\\ud800" escape reads as, and UTF-8 cannot encode): that is written all \\u-escaped, which reads
    back to the same strings."""
    text = json.dumps(value, indent=indent, ensure_ascii=False)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return json.dumps(value, indent=indent)
    return text


def dumps_drivelm(data: DriveLMFile) -> str:
    """The file text: ``indent=4`` like the released files; non-ASCII kept as UTF-8."""
    return json_text(to_json(data), indent=4)


def save_drivelm(data: DriveLMFile, path: Path | str) -> None:
    atomic_write_text(Path(path), dumps_drivelm(data))


# ---------------------------------------------------------------------------------------------
# CLI


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.data.drivelm", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    stats_parser = commands.add_parser("stats", help="print scene, key-frame and QA counts as JSON")
    stats_parser.add_argument("file", type=Path)
    args = parser.parse_args(argv)
    try:
        data = load_drivelm(args.file)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(stats(data), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
