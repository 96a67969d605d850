"""The image-token variant (the paper's I_UniAD tokens): pooled per-camera tokens in camera-major order,
a BevLM that reads them through the same encode/tokens/prefill/answer calls, align training on them
with the encoder frozen, and checkpoints that the app loads (and the viewer refuses with a message)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from app.config import resolve_dataset
from app.models import BASELINE, DISTILLED, check_viewable, load_models
from app.session import Backend
from model.assemble import ModelLoadError, build_bevlm
from model.bev.backbone import BackboneConfig, ImageBackbone
from model.bev.encoder import BevEncoder
from model.bev.history import FrozenBev
from model.bev.image_tokens import ImageTokenConfig, ImageTokenizer
from model.bev.inputs import samples_to_batch
from model.config import ModelConfig, apply_overrides, config_to_dict
from model.data.sample import CAMERA_NAMES
from model.data.split import TrainSplit
from model.data.world.__main__ import main as generate_main
from model.lm.checkpoint import read_checkpoint_info, save_checkpoint
from model.lm.llm import TinySpec, load_llm
from model.lm.projector import TokenSource
from model.train.__main__ import main as train_main
from model.train.config import load_config, tiny_preset

REPO = Path(__file__).resolve().parents[1]
# Tiny preset at 64x128 input: the coarsest FPN level (stride 32) is 2x4 per camera, pooled to 1x2.
IMAGE_MODEL = {"tokens": "image", "image_token_grid": [1, 2], "encoder": {"image_hw": [64, 128]}}


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory) -> Path:
    """One 3-second scene (6 key frames) at camera scale 0.1."""
    out = tmp_path_factory.mktemp("split")
    args = ["--out", str(out), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def llm():
    return load_llm(TinySpec())


def write_config(path: Path, data: dict) -> Path:
    path.write_text(json.dumps(data))
    return path


def train(stage: str, data: Path, out: Path, *extra: str) -> int:
    return train_main([stage, "--preset", "tiny", "--data", str(data), "--out", str(out), *extra])


def losses(out: Path) -> list[float]:
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if r["stage"] == "align" and "event" not in r]


@pytest.fixture(scope="module")
def aligned(split_dir, tmp_path_factory) -> tuple[Path, Path]:
    """detect (2 steps) then align on image tokens on a fixed batch (12 steps); (config file, align out)."""
    root = tmp_path_factory.mktemp("image_runs")
    config = write_config(
        root / "image.json",
        {
            "model": IMAGE_MODEL,
            "data": {"max_samples": 2},  # global batch 2 = the whole split: every step sees the same batch
            "align": {
                "categories": ["behavior"],
                "max_qa_per_sample": None,
                "loop": {"epochs": 100, "checkpoint_every": 100},
                "optim": {"lr": 0.01, "schedule": "constant"},
            },
        },
    )
    detect, align = root / "detect", root / "align"
    assert train("detect", split_dir, detect, "--config", str(config), "--steps", "2") == 0
    args = ["--init", str(detect), "--config", str(config), "--val", str(split_dir), "--steps", "12"]
    assert train("align", split_dir, align, *args) == 0
    return config, align


# ---------------------------------------------------------------------------------------------
# Tokens


def test_pooled_tokens_are_camera_major_max_pools_plus_the_camera_embedding() -> None:
    torch.manual_seed(0)
    coarse = torch.randn(2, 6, 8, 4, 6)  # (B, 6, C, h, w)
    pooled = ImageTokenizer(ImageTokenConfig(channels=8, pool_hw=(2, 3)))
    tokens = pooled.level_tokens(coarse)
    assert tokens.shape == (2, 6 * 2 * 3, 8)
    assert pooled.token_grid([coarse]) == (6, 2, 3)
    cam, row, col = 4, 1, 2  # token cam*6 + row*3 + col is the max over rows 2..3, cols 4..5 of camera 4
    window_max = coarse[1, cam, :, 2:4, 4:6].amax(dim=(1, 2))
    assert torch.allclose(tokens[1, cam * 6 + row * 3 + col], window_max + pooled.camera_embed[cam])
    full = ImageTokenizer(ImageTokenConfig(channels=8))  # the paper's unpooled tokens
    assert full([torch.randn(2, 6, 8, 8, 12), coarse]).shape == (2, 6 * 4 * 6, 8)
    with pytest.raises(ValueError, match="larger than the feature map"):
        ImageTokenizer(ImageTokenConfig(channels=8, pool_hw=(5, 1))).level_tokens(coarse)


def test_level_sizes_match_the_backbone() -> None:
    config = BackboneConfig(
        stem_channels=8, stage_channels=(8, 8, 16, 16), fpn_stages=(2, 3), fpn_channels=16
    )
    with torch.no_grad():
        outs = ImageBackbone(config)(torch.randn(1, 3, 50, 70))  # sides that do not divide by 32
    assert config.level_hw((50, 70)) == tuple(tuple(o.shape[-2:]) for o in outs) == ((4, 5), (2, 3))
    # The shipped 224x400 input: 7x13 per camera, 546 tokens in full; the default pooling gives 108.
    image = apply_overrides(ModelConfig(), {"tokens": "image"}, "x")
    assert image.image_feature_hw == (7, 13) and image.image_token_grid == (3, 6)


def test_bevlm_reads_image_tokens_through_encode_and_tokens(split_dir, llm) -> None:
    config = apply_overrides(tiny_preset().model, IMAGE_MODEL, "x")
    torch.manual_seed(0)
    model = build_bevlm(config, llm).eval()
    n = len(CAMERA_NAMES) * 1 * 2
    assert model.num_bev_tokens == n and model.token_grid == (6, 2)
    assert model.prefix_ids.count(model.bev_context_id) == n
    assert model.bev_positions.tolist() == list(
        range(int(model.bev_positions[0]), int(model.bev_positions[0]) + n)
    )
    modules = model.trainable_modules()
    assert set(modules) == {"image_tokenizer", "projector", "bev_markers", "encoder"}
    assert "camera_embed" in dict(modules["image_tokenizer"].named_parameters())

    split = TrainSplit(split_dir, tiny_preset().data)
    batch = samples_to_batch([split.sample(split.items[1].token)], config.encoder.image_hw)
    with torch.no_grad():
        features = model.encode(batch)
        assert features.shape == (1, 6, 16, 2, 4)  # (B, 6, C, h, w): the coarsest level, before pooling
        # The image path reads the current images only: a previous BEV changes nothing.
        with_history = model.encode(
            batch, prev_bev=torch.zeros(1, 16, 8, 8), T_prev_ego_from_cur_ego=torch.eye(4)
        )
        assert torch.equal(with_history, features)
        tokens = model.tokens(features)
        assert tokens.shape == (1, n, llm.hidden_size)
        with pytest.raises(ValueError, match="reads image tokens"):
            model.tokens(torch.zeros(1, 16, 8, 8))  # a BEV is not what this model reads
        prefix = model.prefill(tokens)
        reply = model.answer(prefix, "Is there a car ahead?", max_new_tokens=3)
    assert reply.token_ids and reply.attention is not None
    assert reply.attention.shape[-2:] == (6, 2)  # the six cameras' 1x2 grids stacked


def test_frozen_cache_keeps_image_features_per_sample(split_dir) -> None:
    config = apply_overrides(tiny_preset().model, IMAGE_MODEL, "x")
    split = TrainSplit(split_dir, tiny_preset().data)
    encoder = BevEncoder(config.encoder)
    cache = FrozenBev(
        encoder,
        split,
        config.encoder.image_hw,
        config.history,
        torch.device("cpu"),
        cache=True,
        image_tokens=True,
    )
    first = cache.get(split.items[:2])
    assert first.shape == (2, 6, 16, 2, 4)
    assert torch.equal(cache.get(split.items[1:2])[0], first[1])  # served from the cache


# ---------------------------------------------------------------------------------------------
# Training and loading


def test_align_on_image_tokens_learns_with_the_encoder_frozen(aligned) -> None:
    _, out = aligned
    values = losses(out)
    assert len(values) == 12
    assert sum(values[-3:]) < 0.8 * sum(values[:3])
    info = read_checkpoint_info(out)
    assert set(info.modules) == {"encoder", "detection", "image_tokenizer", "projector", "bev_markers"}
    assert info.config["model"]["tokens"] == "image"
    val = json.loads((out / "val.json").read_text())
    assert val["qa_samples"] > 0 and val["qa_ce"] == val["qa_ce"]  # measured on image tokens (not NaN)


def test_image_checkpoint_loads_in_the_app_and_answers(aligned, split_dir, llm) -> None:
    _, out = aligned
    models = load_models(llm, {BASELINE: out})
    vm = models.models[BASELINE]
    assert vm.config.tokens is TokenSource.IMAGE and not vm.uses_history
    saved = read_checkpoint_info(out)
    assert saved.llm is not None
    weights = load_file(out / "model.safetensors")
    assert torch.equal(vm.model.image_tokenizer.camera_embed, weights["image_tokenizer.camera_embed"])
    split = TrainSplit(split_dir, tiny_preset().data)
    batch = samples_to_batch([split.sample(split.items[0].token)], vm.image_hw)
    with torch.no_grad():
        reply = vm.model.answer(
            vm.model.prefill(vm.model.tokens(vm.model.encode(batch))), "What is ahead?", 4
        )
    assert reply.token_ids

    # The viewer refuses it with a message naming the checkpoint instead of failing on a heatmap.
    with pytest.raises(ModelLoadError, match=f"--baseline {out}: an image-token model"):
        check_viewable(models)
    with pytest.raises(ModelLoadError, match="needs BEV-token checkpoints"):
        Backend.open(resolve_dataset(split_dir, None, None), models)


def test_distill_refuses_image_tokens(aligned, split_dir, tmp_path, capsys) -> None:
    config, out = aligned
    assert train("distill", split_dir, tmp_path / "d", "--init", str(out), "--config", str(config)) == 2
    assert "trained by align only" in capsys.readouterr().err


def test_bev_checkpoint_configs_still_load_as_bev(llm, tmp_path) -> None:
    # A checkpoint written before the token choice existed: its model config has no "tokens" key.
    config = tiny_preset().model
    saved = config_to_dict(config)
    del saved["tokens"], saved["image_token_grid"]
    torch.manual_seed(3)
    model = build_bevlm(config, llm)
    save_checkpoint(tmp_path / "old", model.trainable_modules(), config={"model": saved}, llm=llm)
    models = load_models(llm, {DISTILLED: tmp_path / "old"})
    vm = models.models[DISTILLED]
    assert vm.config.tokens is TokenSource.BEV and vm.has_bev_tokens and vm.model.downsampler is not None
    assert vm.model.num_bev_tokens == 16
    check_viewable(models)
    # The shipped checkpoints' configs resolve to BEV tokens (written with or without the key).
    shipped = json.loads((REPO / "checkpoints" / "baseline" / "config.json").read_text())["config"]
    assert apply_overrides(ModelConfig(), shipped["model"], "x").tokens is TokenSource.BEV
    assert load_config(None, tiny_preset()).model.tokens is TokenSource.BEV
