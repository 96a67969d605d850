"""Open-ended answers: COCO caption metrics, DriveLM's submission format, and DriveLM's own scores.

``language_scores`` runs pycocoevalcap the way the COCO caption evaluator (and DriveLM's
``language_evaluation.CocoEvaluator``) does: PTB tokenization (lower case, punctuation dropped), then
BLEU-1..4, ROUGE-L, CIDEr(-D) and, optionally, METEOR. The tokenizer and METEOR are Java programs;
METEOR takes ~15 s per call (JVM start and its paraphrase table), so score every answer in one call.

DriveLM's official ``challenge/evaluation.py`` (OpenDriveLab/DriveLM) is reproduced in
``drivelm_evaluate``: per QA item a ``tag`` list selects the metrics (0 accuracy = exact string match,
1 GPT score, 2 language, 3 coordinate match + GPT); in each key frame the first QA is always scored and
sets a "graph" of the GT coordinates its answer matched, and a later QA is scored only if every
coordinate pair in its question is in that graph. The GPT score needs an online model and is left out
(``DriveLMScores.gpt`` is None), so the official final score is not computed either.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.data.atomic import atomic_write_text
from model.data.drivelm import (
    DriveLMFile,
    KeyFrame,
    QAItem,
    QARecord,
    SceneQA,
    iter_qa,
    read_json_file,
)
from model.data.sample import DataError

# ---------------------------------------------------------------------------------------------
# COCO caption metrics


class JavaMissingError(RuntimeError):
    """pycocoevalcap's PTB tokenizer and METEOR need a ``java`` executable on PATH."""


def require_java() -> str:
    """Path of ``java``, or a clear error saying what needs it and how to get it."""
    java = shutil.which("java")
    if java is None:
        raise JavaMissingError(
            "language metrics need Java: pycocoevalcap's PTB tokenizer and METEOR run "
            "stanford-corenlp and meteor-1.5 jars. Install a Java runtime (e.g. "
            "`apt-get install -y openjdk-17-jre-headless`) so that `java -version` works."
        )
    return java


@dataclass(frozen=True)
class LanguageScores:
    """Corpus-level scores, fractions as pycocoevalcap returns them (CIDEr is not capped at 1)."""

    bleu: tuple[float, float, float, float]  # BLEU-1 .. BLEU-4
    rouge_l: float
    cider: float
    meteor: float | None  # None when not computed
    count: int

    @property
    def bleu4(self) -> float:
        return self.bleu[3]

    def as_dict(self) -> dict[str, float | None]:
        """Keys as the COCO evaluator names them (Bleu_1 .. Bleu_4, METEOR, ROUGE_L, CIDEr)."""
        out: dict[str, float | None] = {f"Bleu_{i + 1}": b for i, b in enumerate(self.bleu)}
        out.update({"METEOR": self.meteor, "ROUGE_L": self.rouge_l, "CIDEr": self.cider})
        return out


def _one_line(text: str) -> str:
    # The PTB tokenizer reads one caption per line; any line break inside a caption would shift
    # every later caption onto the wrong reference.
    return " ".join(text.split())


def language_scores(
    predictions: Sequence[str], references: Sequence[str | Sequence[str]], *, meteor: bool = True
) -> LanguageScores:
    """Score ``predictions[i]`` against ``references[i]`` (one string or several)."""
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    if len(predictions) != len(references):
        raise ValueError(f"{len(predictions)} predictions for {len(references)} references")
    if not predictions:
        raise ValueError("language_scores needs at least one prediction")
    require_java()
    gts = {}
    res = {}
    for i, (prediction, refs) in enumerate(zip(predictions, references, strict=True)):
        refs = [refs] if isinstance(refs, str) else list(refs)
        if not refs:
            raise ValueError(f"prediction {i} has no reference")
        gts[i] = [{"caption": _one_line(r)} for r in refs]
        res[i] = [{"caption": _one_line(prediction)}]
    tokenizer = PTBTokenizer()
    gts_tok, res_tok = tokenizer.tokenize(gts), tokenizer.tokenize(res)
    bleu, _ = Bleu(4).compute_score(gts_tok, res_tok, verbose=0)
    rouge, _ = Rouge().compute_score(gts_tok, res_tok)
    cider, _ = Cider().compute_score(gts_tok, res_tok)
    meteor_score = _meteor(gts_tok, res_tok) if meteor else None
    return LanguageScores(
        bleu=tuple(float(b) for b in bleu),
        rouge_l=float(rouge),
        cider=float(cider),
        meteor=meteor_score,
        count=len(predictions),
    )


def _meteor(gts: dict[int, list[str]], res: dict[int, list[str]]) -> float:
    from pycocoevalcap.meteor.meteor import Meteor

    scorer = Meteor()
    try:
        score, _ = scorer.compute_score(gts, res)
    finally:
        # Stop the JVM now rather than whenever __del__ runs (it repeats this harmlessly).
        with scorer.lock:
            scorer.meteor_p.stdin.close()
            scorer.meteor_p.kill()
            scorer.meteor_p.wait()
    return float(score)


# ---------------------------------------------------------------------------------------------
# DriveLM's submission format


@dataclass(frozen=True)
class DriveLMPrediction:
    """One entry of DriveLM's predictions file (``output.json`` of its challenge)."""

    id: str  # "<scene_token>_<frame_token>_<i>", ``QARecord.eval_id``
    question: str
    gt_answer: str
    answer: str


def drivelm_predictions(records: Iterable[QARecord], answers: Mapping[str, str]) -> list[DriveLMPrediction]:
    """Pair each QA with the model's answer (keyed by eval id); a missing answer raises KeyError."""
    out = []
    for record in records:
        if record.eval_id not in answers:
            raise KeyError(f"no answer for QA {record.eval_id} ({record.item.question!r})")
        out.append(
            DriveLMPrediction(
                record.eval_id, record.item.question, record.item.answer or "", answers[record.eval_id]
            )
        )
    return out


def save_drivelm_predictions(predictions: Sequence[DriveLMPrediction], path: Path | str) -> None:
    """A JSON list of {id, question, gt_answer, answer}, as DriveLM's evaluation reads it."""
    records = [
        {"id": p.id, "question": p.question, "gt_answer": p.gt_answer, "answer": p.answer}
        for p in predictions
    ]
    atomic_write_text(Path(path), json.dumps(records, indent=4, ensure_ascii=False) + "\n")


def load_drivelm_predictions(path: Path | str) -> list[DriveLMPrediction]:
    path = Path(path)
    document = read_json_file(path)
    if not isinstance(document, list):
        raise DataError(f"{path}: predictions must be a JSON list, got {type(document).__name__}")
    out = []
    for i, record in enumerate(document):
        if not isinstance(record, dict):
            raise DataError(f"{path}: entry {i}: must be an object, got {type(record).__name__}")
        missing = [k for k in ("id", "question", "gt_answer", "answer") if k not in record]
        if missing:
            raise DataError(f"{path}: entry {i}: missing keys {missing}")
        bad = [k for k in ("id", "question", "gt_answer", "answer") if not isinstance(record[k], str)]
        if bad:
            raise DataError(f"{path}: entry {i}: keys {bad} must be strings")
        out.append(DriveLMPrediction(record["id"], record["question"], record["gt_answer"], record["answer"]))
    return out


# ---------------------------------------------------------------------------------------------
# DriveLM's official scores (challenge/evaluation.py)

_COORD_RE = re.compile(r"\d+\.\d+")  # the official pattern: no sign, a decimal point required
MATCH_PIXELS = 16.0  # a predicted pair hits the nearest remaining GT pair when their L1 distance < 16


def _pairs(text: str, drop_odd: bool, where: str) -> np.ndarray:
    numbers = [float(x) for x in _COORD_RE.findall(text)]
    if len(numbers) % 2:
        if not drop_odd:
            # The official script's reshape(-1, 2) fails here; say where instead of crashing.
            raise DataError(f"{where}: {len(numbers)} decimal numbers in {text!r}; coordinates come in pairs")
        numbers = numbers[:-1]
    return np.array(numbers, dtype=np.float64).reshape(-1, 2)  # (K, 2)


def drivelm_match(answer: str, gt: str, where: str = "QA") -> tuple[list[tuple[float, float]], float]:
    """``match_result``: (matched GT pairs, F1 in [0, 1]) of the coordinate pairs in ``answer`` vs ``gt``.

    Every predicted pair, in order, takes the nearest remaining GT pair by L1 distance; it is a hit if
    that distance is < 16 (and the GT pair is used up), else a false positive. GT pairs left are false
    negatives. The official 1e-8 terms are kept, so no pairs on either side gives F1 = 0."""
    pred = _pairs(answer, drop_odd=True, where=where)
    remaining = _pairs(gt, drop_odd=False, where=where)
    n_gt = len(remaining)
    matched: list[tuple[float, float]] = []
    tp = fp = 0
    for p in pred:
        if len(remaining):
            distances = np.abs(remaining - p).sum(axis=1)  # (K,)
            i = int(np.argmin(distances))  # first minimum, as the official strict "<" scan
            if distances[i] < MATCH_PIXELS:
                tp += 1
                matched.append((float(remaining[i, 0]), float(remaining[i, 1])))
                remaining = np.delete(remaining, i, axis=0)
                continue
        fp += 1
    fn = n_gt - tp
    precision = tp / (tp + fp + 1e-8)
    recall = tp / (tp + fn + 1e-8)
    return matched, 2 * precision * recall / (precision + recall + 1e-8)


@dataclass(frozen=True)
class DriveLMScores:
    accuracy: float | None  # exact-match fraction over tag-0 items (None: no such items)
    match: float | None  # mean coordinate F1 x 100 over tag-3 items (the official ``outs1``)
    language: LanguageScores | None  # BLEU-1..4, ROUGE-L, CIDEr over tag-2 items (no METEOR, as official)
    counts: dict[str, int]  # items scored per metric, and items skipped by the graph rule
    gpt: None = None  # the GPT score is not computed offline; so neither is the final score


def _tags(item: QAItem, where: str) -> list[int]:
    tag = item.extras.get("tag")
    if not isinstance(tag, list) or not all(isinstance(t, int) and not isinstance(t, bool) for t in tag):
        raise DataError(
            f"{where}: QA has no 'tag' list (DriveLM's test files tag every QA; make one with "
            "model.eval.language.challenge_test_file)"
        )
    return tag


def drivelm_evaluate(
    test: DriveLMFile, answers: Mapping[str, str], source: str = "DriveLM test file"
) -> DriveLMScores:
    """DriveLM's ``evaluation.py`` on a tagged test file and answers keyed by eval id (GPT excluded)."""
    accuracy: list[float] = []
    language_pred: list[str] = []
    language_gt: list[str] = []
    match_f1: list[float] = []
    skipped = 0
    graph: list[tuple[float, float]] = []
    previous_frame = None
    for record in iter_qa(test):
        where = f"{source}: QA {record.eval_id}"
        if record.eval_id not in answers:
            raise KeyError(f"{where}: no prediction")
        predict, gt = answers[record.eval_id], record.item.answer or ""
        tags = _tags(record.item, where)
        frame = (record.scene_token, record.frame_token)
        if frame != previous_frame:  # the frame's first QA: always scored, and sets the graph
            previous_frame = frame
            graph, _ = drivelm_match(predict, gt, where)
        elif not all(tuple(q) in graph for q in _pairs(record.item.question, drop_odd=False, where=where)):
            skipped += 1
            continue
        if 0 in tags:
            accuracy.append(1.0 if predict == gt else 0.0)
        if 2 in tags:
            language_pred.append(predict)
            language_gt.append(gt)
        if 3 in tags:
            match_f1.append(100.0 * drivelm_match(predict, gt, where)[1])
    return DriveLMScores(
        accuracy=sum(accuracy) / len(accuracy) if accuracy else None,
        match=sum(match_f1) / len(match_f1) if match_f1 else None,
        language=language_scores(language_pred, language_gt, meteor=False) if language_pred else None,
        counts={
            "accuracy": len(accuracy),
            "language": len(language_pred),
            "match": len(match_f1),
            "skipped_by_graph": skipped,
        },
    )


def challenge_test_file(data: DriveLMFile) -> DriveLMFile:
    """A tagged test file built from a full one with the rules of DriveLM's ``challenge/extract_data.py``.

    Per key frame: the first perception QA whose answer names every key object's description (tag 2);
    the first "What is the moving status of object" QA (tag 0); the first prediction QA whose answer
    holds every key object's tag (tag 3); the first prediction QA whose answer contains "yes" or "no"
    as a substring (tag 0, the script's own test); the first "What actions could the ego vehicle
    take", "lead to a collision" and "safe actions" planning QA (tag 1, GPT only); every behavior QA
    (tag 0). Frames keep their image paths and drop ``key_object_infos``, as the script does.
    """
    scenes = {}
    for scene_token, scene in data.scenes.items():
        frames = {
            frame_token: KeyFrame(
                key_object_infos={},
                qa=_test_qa(frame),
                image_paths=dict(frame.image_paths),
                absent=frozenset({"key_object_infos"}),
            )
            for frame_token, frame in scene.key_frames.items()
        }
        scenes[scene_token] = SceneQA(None, frames, absent=frozenset({"scene_description"}))
    return DriveLMFile(scenes)


def _test_qa(frame: KeyFrame) -> dict[str, tuple[QAItem, ...]]:
    infos = frame.key_object_infos
    descriptions = [(info.visual_description or "").split(".")[0].lower() for info in infos.values()]
    locations = [tag.lower() for tag in infos]

    def answer(item: QAItem) -> str:
        return (item.answer or "").lower()

    perception = _first(frame.items("perception"), lambda i: all(d in answer(i) for d in descriptions), 2)
    perception += _first(
        frame.items("perception"), lambda i: "what is the moving status of object" in i.question.lower(), 0
    )
    prediction = _first(frame.items("prediction"), lambda i: all(loc in answer(i) for loc in locations), 3)
    prediction += _first(frame.items("prediction"), lambda i: "yes" in answer(i) or "no" in answer(i), 0)
    return {
        "perception": tuple(perception),
        "prediction": tuple(prediction),
        "planning": tuple(_planning_questions(frame.items("planning"))),
        "behavior": tuple(_tagged(item, 0) for item in frame.items("behavior")),
    }


def _first(items: Sequence[QAItem], test: Callable[[QAItem], bool], tag: int) -> list[QAItem]:
    for item in items:
        if test(item):
            return [_tagged(item, tag)]
    return []


def _tagged(item: QAItem, tag: int) -> QAItem:
    return dataclasses.replace(item, extras={**item.extras, "tag": [tag]})


def _planning_questions(items: Sequence[QAItem]) -> list[QAItem]:
    # The script's single pass: each of the three kinds is taken once, at its first occurrence.
    kinds = {
        "actions": "what actions could the ego vehicle take",
        "collision": "lead to a collision",
        "safe": "safe actions",
    }
    taken: set[str] = set()
    out = []
    for item in items:
        q = item.question.lower()
        for name, phrase in kinds.items():
            if name not in taken and phrase in q:
                out.append(_tagged(item, 1))
                taken.add(name)
        if len(taken) == len(kinds):
            break
    return out
