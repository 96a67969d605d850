"""Write ``MODEL_CARD.md`` for a checkpoint directory from the provenance its training run recorded.

    .venv/bin/python scripts/model_card.py checkpoints/baseline checkpoints/distilled

Everything in the card comes from ``config.json`` (commands, data, steps, wall time, machine,
validation figures of every stage in the chain), so the card cannot drift from the weights.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from model.data.world.generate import read_split_config
from model.eval.results_json import PIPELINE_FILE

# The stage check of the checkpoint itself, its LLM included (`python -m model.eval.stage_check
# checkpoints/M --train data/train --val data/val > checkpoints/M/llm_check.json`).
LLM_CHECK_FILE = "llm_check.json"


def _stage_rows(chain: list[dict]) -> list[str]:
    rows = ["| stage | items | steps × batch | samples/s | wall | machine |", "|" + " --- |" * 6]
    for s in chain:
        rows.append(
            f"| {s['stage']} | {s['items']} | {s['steps']} × {s['global_batch']} | {s['samples_per_s']:.2f} "
            f"| {s['wall_s'] / 60:.1f} min | {s['machine']} |"
        )
    return rows


def _val_rows(chain: list[dict]) -> list[str]:
    keys = sorted({k for s in chain for k in (s.get("val") or {})})
    rows = ["| stage | " + " | ".join(keys) + " |", "| --- |" + " --- |" * len(keys)]
    for s in chain:
        val = s.get("val") or {}
        cells = [f"{val[k]:.4g}" if isinstance(val.get(k), float) else str(val.get(k, "")) for k in keys]
        rows.append(f"| {s['stage']} | " + " | ".join(cells) + " |")
    return rows


def _distillation_delta(chain: list[dict]) -> list[str]:
    """What distillation changed, from the align (before) and distill (after) validation."""
    by_stage = {s["stage"]: s.get("val") or {} for s in chain}
    if "align" not in by_stage or "distill" not in by_stage:
        return []
    before, after = by_stage["align"], by_stage["distill"]
    det_before = next((s.get("val") or {} for s in chain if s["stage"] == "detect"), {})
    rows = ["## What distillation changed (val split, align -> distill)", ""]
    for key in ("qa_ce", "yes_no_accuracy"):
        if key in before and key in after:
            rows.append(f"- {key}: {before[key]:.4f} -> {after[key]:.4f} ({after[key] - before[key]:+.4f})")
    if "det_loss" in det_before and "det_loss" in after:
        d0, d1 = det_before["det_loss"], after["det_loss"]
        rows.append(f"- det_loss (detect -> distill): {d0:.4f} -> {d1:.4f} ({d1 - d0:+.4f})")
    return [*rows, ""]


def _world_args(dataroot: str | None, version: str) -> str:
    """``--scenes`` (and ``--seconds``) of the split a run used, read from the data on disk: the script's
    defaults may be overridden. The scene table gives the count; the generator's split config the scene
    length (absent for data the generator did not write)."""
    root = Path(dataroot or "")
    table = root / version / "scene.json"
    if not table.is_file():
        return "--scenes N"
    args = f"--scenes {len(json.loads(table.read_text(encoding='utf-8')))}"
    generated = read_split_config(root, version.removeprefix("v1.0-"))
    return args if generated is None else f"{args} --seconds {generated.seconds:g}"


def _budget(config: dict) -> str:
    """Each stage's length as its config set it: ``loop.steps`` where given (it overrides epochs)."""
    parts = []
    for stage in ("detect", "align", "distill", "plan"):
        if stage not in config:
            continue
        loop = config[stage]["loop"]
        steps = loop.get("steps")
        length = f"{steps} steps" if steps is not None else f"{loop['epochs']:g} epoch(s)"
        parts.append(f"{stage} {length}")
    return ", ".join(parts)


def _additions(config: dict) -> list[str]:
    """What this training adds to the paper's path (encoder -> downsampler -> projector -> frozen LLM)."""
    out = []
    detection = config["model"].get("detection", {})
    if detection.get("occupancy_weight", 0.0) > 0:
        out.append(
            "- a dense BEV occupancy branch on the detection head (ten classes and motion, binary "
            f"cross-entropy, weight {detection['occupancy_weight']:g})"
        )
    if config["model"].get("occupancy_tokens", False):
        out.append(
            "- each LLM token also carries the detection head's occupancy probabilities of its cells "
            "(ten classes and motion), appended to the BEV features before the downsampler"
        )
    if config["model"].get("bev_layout", "raster") == "views":
        out.append(
            "- the prompt groups the BEV tokens by view sector, each group after its view's name as text "
            '("front left:"), instead of one row-major block'
        )
    for stage in ("align", "distill"):
        section = config.get(stage, {})
        if section.get("answer_loss", "per_token") == "per_qa":
            out.append(f"- {stage}: the answer loss averaged per QA, not per token")
        if section.get("balance_yes_no", False):
            out.append(f"- {stage}: as many Yes as No answers among each sample's yes/no QA")
        if section.get("existence_only", False):
            every = " (all of a key frame's)" if section.get("max_qa_per_sample") is None else ""
            out.append(f"- {stage}: trained on the existence questions only{every}")
    encoder = config["model"]["encoder"]
    if config.get("detect", {}).get("depth_weight", 0.0) > 0 and encoder.get("depth_bins", 0) > 0:
        weighted = encoder.get("depth_weighted_sca", False)
        how = ", its expected depth weighting the cross-attention" if weighted else ""
        out.append(
            f"- per-pixel depth ({encoder['depth_bins']} bins) and class on the finest image features, "
            f"supervised by the LiDAR points (weight {config['detect']['depth_weight']:g}){how}"
        )
    if encoder.get("forward_lift", False):
        out.append(
            "- the BEV queries start from a forward projection (Lift-Splat) of the finest image features "
            "by the predicted depth, which the BEVFormer layers then refine (FB-BEV's forward half)"
        )
    augment = config.get("detect", {}).get("augment")
    if augment is not None:
        out.append(
            "- detect: BEV data augmentation, each sample encoded in its ego frame rotated by up to "
            f"±{augment['rotate_deg']:g}° and mirrored front/back and left/right "
            f"(p = {augment['flip_x_prob']:g}, {augment['flip_y_prob']:g}), its boxes moved with it"
        )
    z = encoder["grid"].get("z_range")
    if z is not None and list(z) != [-5.0, 3.0]:
        out.append(
            f"- pillar heights z in [{z[0]:g}, {z[1]:g}] m of the ego frame (road at z = 0), where "
            "BEVFormer's [-5, 3] is a LiDAR-frame range"
        )
    return ["## Beside the paper's path", "", *out, ""] if out else []


def _record(directory: Path, name: str) -> dict | None:
    """A JSON record the pipeline wrote beside the weights, or None where this run wrote none."""
    path = directory / name
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


def _learning_curve(directory: Path) -> list[str]:
    """The curve ``scripts/learning_curve.py`` wrote beside the weights (the distilled chain's), as a
    table and its plot, so the next budget choice is read off the card."""
    curve = _record(directory, "learning_curve.json")
    if curve is None:
        return []
    rows = [
        "## Learning curve (val split; training time of the whole chain)",
        "",
        "| run | step | training time | mAP | NDS | val yes/no accuracy |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for p in curve["points"]:
        accuracy = (p.get("val") or {}).get("yes_no_accuracy")
        rows.append(
            f"| {Path(p['run']).name} | {p['step']} | {p['train_s'] / 60:.0f} min "
            f"| {_figure(p['mAP'])} | {_figure(p['NDS'])} | {_figure(accuracy)} |"
        )
    png = directory / "learning_curve.png"
    plot = [f"![learning curve]({png.name})", ""] if png.is_file() else []
    return [*rows, "", *plot]


def _pipeline_wall(directory: Path) -> list[str]:
    """The whole pipeline's wall time as ``scripts/train_shipped.sh`` recorded it (data generation, the
    stages, the stage check and the learning curve), beside the stages' own sum below."""
    record = _record(directory, PIPELINE_FILE)
    if record is None:
        return []
    wall_min = record["wall_s"] / 60
    text = f"`bash scripts/train_shipped.sh`, data generation to learning curve: {wall_min:.0f} min"
    return [text, ""]


def _score_row(name: str, score: dict, train_accuracy: float | None) -> str:
    ci = score.get("ci_vs_majority")
    interval = "" if ci is None else f"[{100 * ci[0]:+.1f}, {100 * ci[1]:+.1f}]"
    train = "" if train_accuracy is None else f"{100 * train_accuracy:.1f} %"
    return (
        f"| {name} | {100 * score['accuracy']:.1f} % | {_figure(score.get('yes_recall'))} | {interval} "
        f"| {train} |"
    )


def _check_rows(check: dict, heading: str) -> list[str]:
    """A ``python -m model.eval.stage_check`` record: its readouts and, after align, the LLM."""
    rows = [
        heading,
        "",
        f"{check['val_questions']} val existence questions on {check['val_frames']} key frames; the "
        f"baselines fitted on {check['train_frames']} train key frames. Sees: **{check['sees']}**.",
        "",
        "| baseline | val accuracy | yes-recall | 95 % interval vs majority (points) | train accuracy |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, score in check["scores"].items():
        rows.append(_score_row(name, score, check["train_accuracy"].get(name, float("nan"))))
    llm = check.get("llm")
    if llm is not None:
        rows.append(_score_row(f"LLM ({llm['llm']})", llm["score"], None))
        rows += ["", f"The LLM's answers parsed as yes or no: {100 * llm['parsed_share']:.1f} %."]
    return [*rows, ""]


def _stage_check(directory: Path) -> list[str]:
    """The gate before align as the pipeline recorded it, and the check of this checkpoint's own LLM
    (``llm_check.json``, written by ``python -m model.eval.stage_check`` on the checkpoint) where run."""
    rows = []
    gate = _record(directory, "stage_check.json")
    if gate is not None:
        rows += _check_rows(gate, "## Stage check before align (does the detect stage's BEV see?)")
    own = _record(directory, LLM_CHECK_FILE)
    if own is not None:
        rows += _check_rows(own, "## Stage check of this checkpoint (does its LLM read its BEV?)")
    return rows


def _figure(value: float | None) -> str:
    return "" if value is None else f"{value:.3f}"


def model_card(directory: Path) -> str:
    config = json.loads((directory / "config.json").read_text(encoding="utf-8"))
    prov = config["config"]["provenance"]
    chain = [*prov.get("chain", []), {k: v for k, v in prov.items() if k != "chain"}]
    total_min = sum(s["wall_s"] for s in chain) / 60
    train_args = _world_args(prov["data"], prov["version"])
    val_args = _world_args(prov.get("val_data"), "v1.0-val")
    llm = config["llm"]
    lines = [
        f"# {directory.name}",
        "",
        f"BEVLM checkpoint trained by this project's commands; frozen LLM `{llm['name']}` "
        f"(sha256 `{llm['content_hash'][:16]}…`, referenced, not stored). Modules: "
        + ", ".join(f"`{m}`" for m in config["modules"])
        + ".",
        "",
        "## Commands (in order)",
        "",
        "```bash",
        *(s["command"] for s in chain),
        "```",
        "",
        "`bash scripts/train_shipped.sh` runs the whole chain, including the data generation "
        f"(`python -m model.data.world --out {prov['data']} --split train {train_args}`, "
        f"`--out {prov.get('val_data')} --split val {val_args}`).",
        "",
        f"## Data and time (the stages' wall: {total_min:.0f} min)",
        "",
        *_pipeline_wall(directory),
        f"Train: `{prov['data']}` ({prov['version']}, QA `{prov['drivelm']}`); "
        f"validation: `{prov.get('val_data')}`.",
        "",
        *_stage_rows(chain),
        "",
        f"Budget: {_budget(config['config'])}; encoder {config['config']['model']['encoder']['embed_dim']} "
        f"channels on a {config['config']['model']['encoder']['grid']['rows']}x"
        f"{config['config']['model']['encoder']['grid']['cols']} BEV grid.",
        "",
        *_additions(config["config"]),
        *_distillation_delta(chain),
        *_stage_check(directory),
        *_learning_curve(directory),
        "## Validation figures (each stage's own validation, on the val split)",
        "",
        *_val_rows(chain),
        "",
        "qa_ce: mean answer cross-entropy per category; yes_no_accuracy: greedy answers to the existence "
        "questions; det_*: CenterPoint losses; plan rows: planner L2 / collision figures.",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    for arg in argv:
        directory = Path(arg)
        (directory / "MODEL_CARD.md").write_text(model_card(directory), encoding="utf-8")
        print(f"wrote {directory / 'MODEL_CARD.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
