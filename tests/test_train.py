"""The training CLI end to end on a one-scene generated split with the tiny LLM: every stage, the
artifacts they chain through, DDP against one process, resume after SIGKILL, and Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from model.assemble import load_bevlm, load_detector
from model.bev.planner import Command, driving_command, future_waypoints
from model.config import ConfigError, apply_overrides, config_to_dict
from model.data.existence_query import parse_existence_question
from model.data.geometry import make_transform, rot_z
from model.data.split import DataConfig, TrainSplit
from model.data.world.__main__ import main as generate_main
from model.lm.checkpoint import read_checkpoint_info
from model.lm.llm import TinySpec, load_llm
from model.lm.projector import BevLayout
from model.train.__main__ import main as train_main
from model.train.config import OptimConfig, TrainConfig, load_config, tiny_preset
from model.train.loop import STATE_DIR, checkpoint_dirs, lr_factor

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
TORCHRUN = str(Path(sys.executable).with_name("torchrun"))


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory) -> Path:
    """One 3-second scene (6 key frames) at camera scale 0.1."""
    out = tmp_path_factory.mktemp("split")
    args = ["--out", str(out), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    return out


def train(stage: str, data: Path, out: Path, *extra: str) -> int:
    return train_main([stage, "--preset", "tiny", "--data", str(data), "--out", str(out), *extra])


def metrics(out: Path, stage: str) -> list[dict]:
    lines = (out / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["stage"] == stage and "event" not in r]


def weights(out: Path) -> dict[str, torch.Tensor]:
    return load_file(out / "model.safetensors")


def write_config(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


# ---------------------------------------------------------------------------------------------
# Config


def test_config_overrides_apply_on_the_preset_and_round_trip(tmp_path):
    path = write_config(
        tmp_path / "c.json",
        {
            "align": {"optim": {"lr": 0.01}},
            "model": {"projector": {"downsample": "avg_pool", "token_grid": [2, 2]}},
        },
    )
    config = load_config(path, tiny_preset())
    assert config.align.optim.lr == 0.01
    assert config.model.projector.downsample.value == "avg_pool"
    assert config.model.projector.token_grid == (2, 2)
    assert config.align.loop == tiny_preset().align.loop  # untouched keys keep the preset's values
    assert apply_overrides(TrainConfig(), config_to_dict(config), "x") == config


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"align": {"optim": {"lrr": 1}}}, "align: optim: unknown key(s) ['lrr']"),
        ({"detect": {"loop": {"global_batch": "4"}}}, "detect: loop: global_batch: expected an integer"),
        ({"model": {"projector": {"downsample": "median"}}}, "'median' is not one of"),
        ({"distill": {"categories": ["driving"]}}, "distill.categories must be a non-empty subset"),
        ({"detect": {"loop": {"global_batch": 3, "micro_batch": 2}}}, "must be a positive multiple"),
        # A size that would allocate gigabytes while building the model is refused before building.
        ({"model": {"encoder": {"num_layers": 100000}}}, "model.encoder.num_layers = 100000 is outside"),
        ({"model": {"projector": {"token_grid": [10, 0]}}}, "model.projector.token_grid[1] = 0 is outside"),
    ],
)
def test_config_errors_name_the_file_and_key(tmp_path, data, message):
    path = write_config(tmp_path / "bad.json", data)
    with pytest.raises(ConfigError) as e:
        load_config(path, tiny_preset())
    assert str(path) in str(e.value)
    assert message in str(e.value)


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    optim = OptimConfig(lr=1.0, warmup_steps=4, min_lr_ratio=0.1)
    factors = [lr_factor(step, 20, optim) for step in range(20)]
    assert factors[:4] == [0.25, 0.5, 0.75, 1.0]
    assert all(a >= b for a, b in zip(factors[3:], factors[4:], strict=False))
    assert factors[-1] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 15 / 16)))


def test_plan_targets_are_future_ego_positions_in_the_current_frame():
    # The ego drives along global +y (yaw 90 deg) at 4 m/s: 2 m per key frame, straight ahead in its frame.
    poses = [make_transform(rot_z(math.pi / 2), (10.0, 2.0 * k, 0.0)) for k in range(5)]
    waypoints, valid = future_waypoints(poses[0], poses[1:], num_waypoints=6)
    np.testing.assert_allclose(waypoints[:4], [[2, 0], [4, 0], [6, 0], [8, 0]], atol=1e-9)
    assert valid.tolist() == [True] * 4 + [False] * 2
    assert driving_command(waypoints, valid, 2.0) is Command.GO_STRAIGHT
    left = np.array([[2.0, 0.5], [4.0, 2.5]], dtype=np.float32)
    assert driving_command(left, np.array([True, True]), 2.0) is Command.TURN_LEFT


# ---------------------------------------------------------------------------------------------
# The stage chain


@pytest.fixture(scope="module")
def chain(split_dir, tmp_path_factory) -> dict[str, Path]:
    """detect -> align -> distill -> plan (on both) and rand-aux, two steps each, validated on the split."""
    root = tmp_path_factory.mktemp("chain")
    runs = {name: root / name for name in ("detect", "align", "distill", "rand-aux", "baseline", "distilled")}
    val = ["--val", str(split_dir), "--steps", "2"]
    assert train("detect", split_dir, runs["detect"], *val) == 0
    assert train("align", split_dir, runs["align"], "--init", str(runs["detect"]), *val) == 0
    assert train("distill", split_dir, runs["distill"], "--init", str(runs["align"]), *val) == 0
    assert train("rand-aux", split_dir, runs["rand-aux"], "--init", str(runs["align"]), *val) == 0
    assert train("plan", split_dir, runs["baseline"], "--init", str(runs["align"]), *val) == 0
    assert train("plan", split_dir, runs["distilled"], "--init", str(runs["distill"]), *val) == 0
    return runs


def test_every_stage_trains_with_finite_losses_and_validates(chain):
    stage_of = {"baseline": "plan", "distilled": "plan"}
    for name, out in chain.items():
        stage = stage_of.get(name, name)
        records = metrics(out, stage)
        assert [r["step"] for r in records] == [1, 2], name
        assert all(math.isfinite(r["loss"]) for r in records), name
        val = json.loads((out / "val.json").read_text())
        assert val and all(math.isfinite(v) for v in val.values()), name
    assert {"qa_ce", "yes_no_accuracy", "det_loss"} <= set(
        json.loads((chain["distill"] / "val.json").read_text())
    )
    assert {"l2_at_1s", "l2_avg_1s"} <= set(json.loads((chain["baseline"] / "val.json").read_text()))


def test_artifacts_hold_the_right_modules_and_frozen_parts_stay_frozen(chain):
    projector = {"downsampler", "projector", "bev_markers"}
    expected = {
        "detect": {"encoder", "detection"},
        "align": {"encoder", "detection", *projector},
        "distill": {"encoder", "detection", *projector},
        "rand-aux": {"encoder", "detection"},  # the random decoder's projector is no use to the real LLM
        "baseline": {"encoder", "detection", *projector, "planner"},
        "distilled": {"encoder", "detection", *projector, "planner"},
    }
    for name, modules in expected.items():
        info = read_checkpoint_info(chain[name])
        assert set(info.modules) == modules, name
        assert info.config["provenance"]["stage"] == ("plan" if name in ("baseline", "distilled") else name)
    assert read_checkpoint_info(chain["baseline"]).llm is not None
    assert len(read_checkpoint_info(chain["distilled"]).config["provenance"]["chain"]) == 3

    def encoder(name: str) -> dict[str, torch.Tensor]:
        return {k: v for k, v in weights(chain[name]).items() if k.startswith("encoder.")}

    def same(a: dict, b: dict) -> bool:
        return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    assert same(encoder("detect"), encoder("align"))  # align trains only the projector
    assert same(encoder("align"), encoder("baseline"))  # plan trains only the planner
    assert same(encoder("distill"), encoder("distilled"))
    assert not same(encoder("align"), encoder("distill"))  # distillation changed the encoder
    assert not same(encoder("align"), encoder("rand-aux"))


def test_plan_needs_an_init_with_an_encoder(split_dir, tmp_path, capsys):
    assert train("plan", split_dir, tmp_path / "plan") == 2
    assert "--init DIR is required" in capsys.readouterr().err


def test_an_init_trained_with_another_encoder_is_refused(split_dir, chain, tmp_path, capsys):
    config = write_config(tmp_path / "c.json", {"model": {"history": False}})
    args = ["--init", str(chain["detect"]), "--config", str(config)]
    assert train("align", split_dir, tmp_path / "align", *args) == 2
    assert "model.history: True != False" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Learning on a repeated batch


def test_detect_loss_decreases_on_a_repeated_batch(split_dir, tmp_path):
    config = write_config(
        tmp_path / "c.json",
        {
            "data": {"max_samples": 2},  # global batch 2 = the whole split: every step sees the same batch
            "detect": {
                "loop": {"epochs": 100, "checkpoint_every": 100},
                "optim": {"lr": 0.003, "schedule": "constant"},
            },
        },
    )
    assert train("detect", split_dir, tmp_path / "run", "--config", str(config), "--steps", "12") == 0
    losses = [r["loss"] for r in metrics(tmp_path / "run", "detect")]
    assert sum(losses[-3:]) < 0.9 * sum(losses[:3])


def test_augmented_detect_is_seeded_by_stream_position_and_moves_the_targets(split_dir, tmp_path):
    """Two runs with BEV augmentation train the same weights (the frames are drawn from the seed and
    each sample's stream position, so a resumed run sees the same batches); a run without it differs."""
    config = write_config(tmp_path / "c.json", {"detect": {"augment": {"rotate_deg": 45.0}}})
    for name in ("a", "b"):
        assert train("detect", split_dir, tmp_path / name, "--config", str(config), "--steps", "3") == 0
    assert train("detect", split_dir, tmp_path / "plain", "--steps", "3") == 0
    a, b, plain = (weights(tmp_path / n) for n in ("a", "b", "plain"))
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert any(not torch.equal(a[key], plain[key]) for key in a)
    augmented = [r["heatmap"] for r in metrics(tmp_path / "a", "detect")]
    assert augmented != [r["heatmap"] for r in metrics(tmp_path / "plain", "detect")]


def test_align_loss_decreases_on_a_repeated_batch(split_dir, chain, tmp_path):
    config = write_config(
        tmp_path / "c.json",
        {
            "data": {"max_samples": 2},
            # One QA per sample (behavior), all of it every step: a fixed batch.
            "align": {
                "categories": ["behavior"],
                "max_qa_per_sample": None,
                "loop": {"epochs": 100, "checkpoint_every": 100},
                "optim": {"lr": 0.01, "schedule": "constant"},
            },
        },
    )
    out = tmp_path / "run"
    assert (
        train(
            "align", split_dir, out, "--init", str(chain["detect"]), "--config", str(config), "--steps", "12"
        )
        == 0
    )
    losses = [r["loss"] for r in metrics(out, "align")]
    assert sum(losses[-3:]) < 0.8 * sum(losses[:3])


def test_existence_only_align_packs_every_existence_question_and_nothing_else(split_dir, chain, tmp_path):
    split = TrainSplit(split_dir, DataConfig(max_samples=1))
    (item,) = split.items
    pairs = item.qa_in(("perception",))
    existence = [p for p in pairs if parse_existence_question(p.question) is not None]
    assert 0 < len(existence) < len(pairs)  # the sample has other perception QA to leave out
    config = write_config(
        tmp_path / "c.json",
        {
            "data": {"max_samples": 1},
            "align": {"existence_only": True, "max_qa_per_sample": None, "loop": {"global_batch": 1}},
        },
    )
    out = tmp_path / "run"
    init = ["--init", str(chain["detect"]), "--config", str(config), "--steps", "2"]
    assert train("align", split_dir, out, *init) == 0
    assert [r["qa_per_sample"] for r in metrics(out, "align")] == [len(existence)] * 2


def test_existence_only_needs_the_perception_category(tmp_path):
    data = {"distill": {"existence_only": True, "categories": ["planning"]}}
    path = write_config(tmp_path / "c.json", data)
    with pytest.raises(ConfigError, match="distill.existence_only needs 'perception'"):
        load_config(path, tiny_preset())


# ---------------------------------------------------------------------------------------------
# Distributed and interrupted runs


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "PYTHONPATH": str(REPO)}


def test_ddp_two_processes_match_one_process(split_dir, chain, tmp_path):
    """Two gloo processes, each half of the global batch, give the weights one process gets."""
    common = ["--preset", "tiny", "--data", str(split_dir), "--init", str(chain["align"]), "--steps", "3"]
    ddp = subprocess.run(
        [
            TORCHRUN,
            "--standalone",
            "--nproc_per_node=2",
            "-m",
            "model.train",
            "distill",
            *common,
            "--out",
            str(tmp_path / "ddp"),
        ],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    assert train_main(["distill", *common, "--out", str(tmp_path / "one")]) == 0
    a, b = weights(tmp_path / "ddp"), weights(tmp_path / "one")
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-5, msg=key)
    assert (
        json.loads((tmp_path / "ddp" / "config.json").read_text())["config"]["provenance"]["world_size"] == 2
    )


def _start_detect(split_dir: Path, out: Path, steps: int) -> subprocess.Popen:
    return subprocess.Popen(
        [
            PYTHON,
            "-m",
            "model.train",
            "detect",
            "--preset",
            "tiny",
            "--data",
            str(split_dir),
            "--out",
            str(out),
            "--steps",
            str(steps),
        ],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for_checkpoint(proc: subprocess.Popen, out: Path, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not checkpoint_dirs(out):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.02)


STEPS = 12  # long enough that a run cannot finish between its first checkpoint (step 2) and the signal


def test_resume_after_sigkill_continues_and_equals_an_uninterrupted_run(split_dir, tmp_path, capsys):
    out = tmp_path / "killed"
    proc = _start_detect(split_dir, out, STEPS)
    _wait_for_checkpoint(proc, out)
    proc.kill()
    proc.wait()
    assert not (out / "model.safetensors").exists()
    saved_step = checkpoint_dirs(out)[0][0]
    assert 0 < saved_step < STEPS
    # What a kill in the middle of a later save leaves: a temp folder and a torn newer checkpoint.
    (out / STATE_DIR / ".tmp-step-00000099-x").mkdir()
    torn = out / STATE_DIR / "step-00000099"
    torn.mkdir()
    (torn / "state.json").write_text("{")

    assert train("detect", split_dir, out, "--steps", str(STEPS), "--resume") == 0
    err = capsys.readouterr().err
    assert "skipping unreadable checkpoint" in err
    assert f"(step {saved_step} of {STEPS})" in err
    records = metrics(out, "detect")
    assert [r["step"] for r in records] == list(range(1, STEPS + 1))  # nothing lost, nothing twice
    assert not (out / STATE_DIR).exists()  # a finished run keeps only its artifact

    assert train("detect", split_dir, tmp_path / "straight", "--steps", str(STEPS)) == 0
    a, b = weights(out), weights(tmp_path / "straight")
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)


def test_sigint_saves_a_checkpoint_and_exits_cleanly(split_dir, tmp_path):
    out = tmp_path / "interrupted"
    proc = _start_detect(split_dir, out, STEPS)
    _wait_for_checkpoint(proc, out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGINT, err[-3000:]
    assert "Traceback" not in err
    assert "stopped at step" in err
    assert not (out / "model.safetensors").exists()
    stopped = checkpoint_dirs(out)[0][0]
    state = json.loads((checkpoint_dirs(out)[0][1] / "state.json").read_text())
    assert state["step"] == stopped and max(r["step"] for r in metrics(out, "detect")) == stopped
    with pytest.raises(SystemExit, match="pass --resume"):  # a plain rerun would overwrite the run
        train("detect", split_dir, out, "--steps", str(STEPS))
    assert train("detect", split_dir, out, "--steps", str(STEPS), "--resume") == 0
    assert (out / "model.safetensors").is_file()


def test_a_finished_out_is_not_trained_over(split_dir, chain, capsys):
    before = weights(chain["detect"])
    assert train("detect", split_dir, chain["detect"], "--steps", "2") == 2
    assert "holds a finished artifact" in capsys.readouterr().err
    after = weights(chain["detect"])
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_snapshots_outlive_the_resumable_state_and_load_as_artifacts(split_dir, tmp_path):
    config = write_config(
        tmp_path / "c.json",
        {"detect": {"loop": {"checkpoint_every": 2, "snapshot_every": 2}}},
    )
    out = tmp_path / "run"
    assert train("detect", split_dir, out, "--config", str(config), "--steps", "5") == 0
    assert not (out / STATE_DIR).exists()  # the resumable state is gone once the stage ends ...
    snaps = sorted((out / "snapshots").iterdir())
    assert [p.name for p in snaps] == ["step-00000002", "step-00000004"]  # ... the snapshots stay
    for step, snap in zip((2, 4), snaps, strict=True):
        info = read_checkpoint_info(snap)
        assert info.config["snapshot"]["step"] == step and info.config["snapshot"]["train_s"] > 0
        detector = load_detector(snap)  # a whole artifact: the model config travels with it
        assert detector.model == load_detector(out).model
    early, final = load_file(snaps[0] / "model.safetensors"), weights(out)
    assert set(early) == set(final)
    assert any(not torch.equal(early[k], final[k]) for k in final)  # three more steps moved the weights


def test_snapshot_every_must_be_a_multiple_of_checkpoint_every(tmp_path):
    with pytest.raises(ConfigError, match="snapshot_every"):
        apply_overrides(
            TrainConfig(), {"detect": {"loop": {"checkpoint_every": 4, "snapshot_every": 6}}}, "t"
        )


def _existence_align_rows(
    data: Path, detect: Path, tmp_path: Path, align: dict, steps: int, max_samples: int | None = None
) -> list[dict]:
    """Metrics rows of an existence-only align run (every existence question packed) with ``align``'s
    overrides, from ``detect``."""
    overrides = {"existence_only": True, "max_qa_per_sample": None, **align}
    config = write_config(tmp_path / "c.json", {"data": {"max_samples": max_samples}, "align": overrides})
    out = tmp_path / "run"
    init = ["--init", str(detect), "--config", str(config), "--steps", str(steps)]
    assert train("align", data, out, *init) == 0
    rows = metrics(out, "align")
    assert all(math.isfinite(r["loss"]) for r in rows)
    return rows


def test_align_with_sector_knockouts_trains(split_dir, chain, tmp_path):
    align = {"sector_knockout": 1.0, "loop": {"global_batch": 1}}
    rows = _existence_align_rows(split_dir, chain["detect"], tmp_path, align, steps=2, max_samples=1)
    assert [r["knockouts"] for r in rows] == [1.0, 1.0]  # the sample has a Yes existence question


def test_align_with_sector_swaps_trains(chain, tmp_path):
    # Two scenes, so a swap's donor comes from the other one.
    data = tmp_path / "two"
    args = ["--out", str(data), "--split", "train", "--scenes", "2", "--seed", "1", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "2", "--workers", "1", "--quiet"]) == 0
    align = {"sector_swap": 1.0, "loop": {"global_batch": 2}}
    rows = _existence_align_rows(data, chain["detect"], tmp_path, align, steps=3)
    assert all(r["knockouts"] == 0 for r in rows) and sum(r["swaps"] for r in rows) > 0


def test_align_with_the_views_layout_saves_and_reloads_it(split_dir, chain, tmp_path):
    config = write_config(tmp_path / "c.json", {"model": {"bev_layout": "views"}})
    out = tmp_path / "views"
    assert (
        train(
            "align", split_dir, out, "--init", str(chain["detect"]), "--config", str(config), "--steps", "1"
        )
        == 0
    )
    assert read_checkpoint_info(out).config["model"]["bev_layout"] == "views"
    loaded = load_bevlm("views", out, load_llm(TinySpec()))
    prompt = loaded.model.tokenizer.decode(loaded.model.prefix_ids)
    assert "front left:" in prompt and "back:" in prompt
    # A checkpoint from before the field existed reads as the raster layout it was trained with.
    old = tmp_path / "old"
    shutil.copytree(out, old, ignore=shutil.ignore_patterns(STATE_DIR))
    meta = json.loads((old / "config.json").read_text())
    del meta["config"]["model"]["bev_layout"]
    (old / "config.json").write_text(json.dumps(meta))
    assert load_bevlm("old", old, load_llm(TinySpec())).model.config.bev_layout is BevLayout.RASTER


def test_occupancy_tokens_train_through_align_and_distill_and_reload_on_their_head(
    split_dir, tmp_path, capsys
):
    model = {"detection": {"occupancy_weight": 1.0}, "occupancy_tokens": True, "bev_layout": "views"}
    config = str(write_config(tmp_path / "c.json", {"model": model}))
    runs = {name: tmp_path / name for name in ("detect", "align", "distill")}
    assert train("detect", split_dir, runs["detect"], "--config", config, "--steps", "1") == 0
    assert (
        train(
            "align",
            split_dir,
            runs["align"],
            "--init",
            str(runs["detect"]),
            "--config",
            config,
            "--steps",
            "1",
        )
        == 0
    )
    assert (
        train(
            "distill",
            split_dir,
            runs["distill"],
            "--init",
            str(runs["align"]),
            "--config",
            config,
            "--steps",
            "1",
        )
        == 0
    )
    stored = load_file(runs["distill"] / "model.safetensors")
    # The downsampler reads the BEV channels and the eleven occupancy channels.
    assert stored["projector.norm.weight"].shape == (16 + 11,)
    loaded = load_bevlm("distilled", runs["distill"], load_llm(TinySpec()))
    assert loaded.model.occupancy is loaded.detection  # the tokens read the checkpoint's own head
    bev = torch.randn(1, 16, 8, 8)
    with torch.no_grad():
        tokens = loaded.model.tokens(bev)
        loaded.detection.occupancy[-1].bias.add_(5.0)  # every cell more occupied
        assert not torch.allclose(loaded.model.tokens(bev), tokens)
    # An align init without occupancy tokens has another projector: the config mismatch says so.
    plain = str(write_config(tmp_path / "plain.json", {"model": {"detection": {"occupancy_weight": 1.0}}}))
    assert train("distill", split_dir, tmp_path / "x", "--init", str(runs["align"]), "--config", plain) != 0
    assert "model.occupancy_tokens: True != False" in capsys.readouterr().err


def test_occupancy_tokens_need_the_occupancy_branch(tmp_path):
    path = write_config(tmp_path / "c.json", {"model": {"occupancy_tokens": True}})
    with pytest.raises(ConfigError, match="occupancy_weight"):
        load_config(path, tiny_preset())


@pytest.mark.parametrize("field", ["sector_knockout", "sector_swap"])
def test_sector_counterfactuals_are_probabilities(tmp_path, field):
    path = write_config(tmp_path / "c.json", {"align": {field: 1.5}})
    with pytest.raises(ConfigError, match=f"align.{field} is a probability"):
        load_config(path, tiny_preset())
