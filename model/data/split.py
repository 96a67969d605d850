"""One nuScenes-format split with its DriveLM QA file, as key-frame items: what training iterates and
evaluation scores.

An item is one key frame (sample): its token, its scene neighbours (the previous key frame for the
encoder's temporal input, the following ones for planning targets) and its QA.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

from model.data.answers import parse_yes_no
from model.data.drivelm import QA_CATEGORIES, DriveLMFile, load_drivelm
from model.data.nuscenes import NuScenes
from model.data.sample import DataError, Sample


@dataclass(frozen=True)
class DataConfig:
    # nuScenes version folder under --data (e.g. "v1.0-train"); None: the only folder holding sample.json.
    version: str | None = None
    # DriveLM QA file, relative to --data; None: the only *.json at the top of --data naming "drivelm".
    drivelm: str | None = None
    # Use only the first N samples (scene order) of the split; None: all.
    max_samples: int | None = None


FUTURE_KEY_FRAMES = 12  # planning targets: the planner uses its first num_waypoints (6 = 3 s at 2 Hz)


@dataclass(frozen=True)
class QAPair:
    category: str  # one of QA_CATEGORIES
    question: str
    answer: str


@dataclass(frozen=True)
class SplitItem:
    token: str
    scene_token: str
    prev_token: str | None  # the previous key frame of the same scene
    future_tokens: tuple[str, ...]  # up to FUTURE_KEY_FRAMES following key frames of the same scene
    qa: tuple[QAPair, ...]  # every QA with an answer, in DriveLM's category order

    def qa_in(self, categories: tuple[str, ...]) -> tuple[QAPair, ...]:
        return tuple(pair for pair in self.qa if pair.category in categories)


def find_version(root: Path, version: str | None) -> str:
    """The nuScenes version folder under ``root``: ``version`` if given, else the only one."""
    if version is not None:
        if not (root / version / "sample.json").is_file():
            raise DataError(f"{root / version}: no nuScenes tables (sample.json) there")
        return version
    found = sorted(p.parent.name for p in root.glob("*/sample.json"))
    if len(found) != 1:
        raise DataError(
            f"{root}: expected exactly one nuScenes version folder holding sample.json, found {found}; "
            "set data.version in the config"
        )
    return found[0]


def find_drivelm(root: Path, name: str | None) -> Path | None:
    """The DriveLM QA file: ``root / name`` if given, else the only top-level ``*drivelm*.json`` (or None)."""
    if name is not None:
        path = root / name
        if not path.is_file():
            raise DataError(f"{path}: DriveLM QA file is missing")
        return path
    found = sorted(p for p in root.glob("*.json") if "drivelm" in p.name.lower())
    if len(found) > 1:
        raise DataError(
            f"{root}: several DriveLM files {[p.name for p in found]}; set data.drivelm in the config"
        )
    return found[0] if found else None


class TrainSplit:
    """A nuScenes-format split (``root``) and its DriveLM QA, as :class:`SplitItem` in scene/time order."""

    def __init__(self, root: Path | str, config: DataConfig | None = None) -> None:
        config = config or DataConfig()
        self.root = Path(root)
        self.version = find_version(self.root, config.version)
        self.nusc = NuScenes(self.root, self.version)
        self.drivelm_path = find_drivelm(self.root, config.drivelm)
        drivelm = load_drivelm(self.drivelm_path) if self.drivelm_path is not None else None
        self.items: list[SplitItem] = self._build_items(drivelm)
        if config.max_samples is not None:
            self.items = self.items[: config.max_samples]
        if not self.items:
            raise DataError(f"{self.root / self.version}: the split has no samples")
        self._by_token = {item.token: item for item in self.items}

    def _build_items(self, drivelm: DriveLMFile | None) -> list[SplitItem]:
        qa_by_sample: dict[str, tuple[QAPair, ...]] = {}
        if drivelm is not None:
            for scene in drivelm.scenes.values():
                for token, frame in scene.key_frames.items():
                    qa_by_sample[token] = tuple(
                        QAPair(category, item.question, item.answer)
                        for category, item in frame.all_qa()
                        if item.answer is not None
                    )
        items = []
        for scene in self.nusc.scenes():
            tokens = self.nusc.scene_samples(scene.token)
            for i, token in enumerate(tokens):
                items.append(
                    SplitItem(
                        token=token,
                        scene_token=scene.token,
                        prev_token=tokens[i - 1] if i > 0 else None,
                        future_tokens=tuple(tokens[i + 1 : i + 1 + FUTURE_KEY_FRAMES]),
                        qa=qa_by_sample.get(token, ()),
                    )
                )
        return items

    def sample(self, token: str) -> Sample:
        return self.nusc.sample(token)

    def item(self, token: str) -> SplitItem:
        return self._by_token[token]

    def with_qa(self, categories: tuple[str, ...] = QA_CATEGORIES) -> list[SplitItem]:
        """Items with at least one QA in ``categories``; raises if the split has none (no QA file...)."""
        items = [item for item in self.items if item.qa_in(categories)]
        if not items:
            where = self.drivelm_path or f"{self.root} (no *drivelm*.json found)"
            raise DataError(f"{where}: no QA in categories {categories} for the samples of this split")
        return items


def select_qa(
    pairs: tuple[QAPair, ...],
    limit: int | None,
    seed: int,
    epoch: int,
    token: str,
    balance_yes_no: bool = False,
) -> list[QAPair]:
    """At most ``limit`` of a sample's QA, a fresh seeded subset each epoch (all of them in file order
    when ``limit`` is None or not exceeded); the subset keeps file order.

    With ``balance_yes_no``, the pool drawn from holds as many "Yes." as "No." QA (a seeded choice of
    the more frequent answer's QA is left out this epoch), so that the subset does not teach the prior."""
    rng = random.Random(f"{seed}/qa/{epoch}/{token}")
    pool = list(range(len(pairs)))
    if balance_yes_no:
        answers = [parse_yes_no(p.answer) for p in pairs]
        yes = [i for i in pool if answers[i] is True]
        no = [i for i in pool if answers[i] is False]
        n = min(len(yes), len(no))
        kept = set(rng.sample(yes, n)) | set(rng.sample(no, n))
        pool = [i for i in pool if answers[i] is None or i in kept]
    if limit is not None and len(pool) > limit:
        pool = sorted(rng.sample(pool, limit))
    return [pairs[i] for i in pool]


def spread(items: list, count: int) -> list:
    """At most ``count`` items evenly spaced over the list (validation: every scene, not the first)."""
    if len(items) <= count:
        return list(items)
    return [items[i * len(items) // count] for i in range(count)]
