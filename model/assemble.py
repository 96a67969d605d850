"""The one place a model is assembled: from a :class:`~model.config.ModelConfig`, or from a checkpoint
directory that training wrote.

Training, evaluation and the viewer build a BEVLM, a planner or a head only through these functions, so
a checkpoint means the same network everywhere:

- :func:`build_bevlm` / :func:`bevlm_config`: encoder + downsampler (or image tokenizer) + projector on a
  frozen LLM, shaped from a ModelConfig (training builds its stages with them);
- :func:`load_bevlm`: a checkpoint's BEVLM on a given LLM, loaded strictly, with the heads it carries;
- :func:`load_planner`: a checkpoint's encoder and planning head only (planning never needs the LLM);
- :func:`load_detector`: a checkpoint's encoder and detection head only;
- :func:`checkpoint_model_config` / :func:`checkpoint_planner_config`: what a checkpoint says it is.

Checkpoint files are ``model.lm.checkpoint`` directories (safetensors + config.json, the LLM referenced
by name and content hash). A checkpoint that is missing or does not load is a :class:`ModelLoadError`
naming the directory and the reason; nothing here falls back to random weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from model.bev.detection import DetectionHead
from model.bev.encoder import BevEncoder
from model.bev.planner import PlannerConfig, PlannerHead
from model.config import ConfigError, ModelConfig, apply_overrides
from model.data.geometry import BevGrid
from model.lm.bevlm import BevLM, BevLmConfig
from model.lm.checkpoint import (
    CONFIG_FILE,
    CheckpointError,
    CheckpointInfo,
    load_checkpoint,
    read_checkpoint_info,
)
from model.lm.llm import LoadedLlm
from model.lm.projector import TokenSource

HEADS = ("detection", "planner")  # modules a BEVLM checkpoint may carry beside the BEVLM's own


class ModelLoadError(ValueError):
    """A checkpoint that is missing or cannot be used; the message names the directory and the reason."""


# ---------------------------------------------------------------------------------------------
# From a config


def bevlm_config(model: ModelConfig) -> BevLmConfig:
    """The BevLM's own shape (token source, projector, grids) from the model config."""
    grid = model.encoder.grid
    return BevLmConfig(
        bev_channels=model.encoder.embed_dim,
        bev_hw=(grid.rows, grid.cols),
        bev_xy_range=(grid.x_range, grid.y_range),
        bev_layout=model.bev_layout,
        occupancy_tokens=model.occupancy_tokens,
        projector=model.projector,
        tokens=model.tokens,
        image_hw=model.image_feature_hw,
        image_token_grid=model.image_token_grid,
    )


def build_bevlm(
    config: ModelConfig, llm: LoadedLlm, with_encoder: bool = True, detection: DetectionHead | None = None
) -> BevLM:
    """Encoder (unless ``with_encoder`` is False: a stage that holds its encoder apart) + downsampler +
    projector on ``llm``, with weights from the current RNG. ``detection``: the head whose occupancy
    ``model.occupancy_tokens`` reads (the caller loads and trains it; ignored otherwise)."""
    encoder = BevEncoder(config.encoder) if with_encoder else None
    return BevLM(encoder, llm, bevlm_config(config), detection if config.occupancy_tokens else None)


# ---------------------------------------------------------------------------------------------
# From a checkpoint


def checkpoint_model_config(info: CheckpointInfo) -> ModelConfig:
    """The ModelConfig in a checkpoint's config: a training run's whole config (key "model") or a bare
    ModelConfig (key "encoder" at the top)."""
    saved, where = info.config, f"{info.path}/{CONFIG_FILE}"
    if isinstance(saved, dict) and isinstance(saved.get("model"), dict):
        return apply_overrides(ModelConfig(), saved["model"], f"{where}: config.model")
    if isinstance(saved, dict) and "encoder" in saved:
        return apply_overrides(ModelConfig(), saved, f"{where}: config")
    raise ConfigError(f"{where}: the config holds no model section (expected 'model' or 'encoder' keys)")


def checkpoint_planner_config(info: CheckpointInfo) -> PlannerConfig:
    """The planning head's config (``plan.planner`` of the training run; the defaults where absent)."""
    saved = info.config if isinstance(info.config, dict) else {}
    plan = saved.get("plan", {})
    where = f"{info.path}/{CONFIG_FILE}: config.plan"
    if not isinstance(plan, dict):
        raise ConfigError(f"{where}: expected a JSON object, got {type(plan).__name__}")
    return apply_overrides(PlannerConfig(), plan.get("planner", {}), f"{where}.planner")


def build_head(name: str, info: CheckpointInfo, config: ModelConfig) -> nn.Module | None:
    """The training head ``name`` ("detection", "planner") shaped as ``info``'s checkpoint stores it,
    or None for a module that is no head."""
    if name == "detection":
        return DetectionHead(config.detection)
    if name == "planner":
        return PlannerHead(checkpoint_planner_config(info))
    return None


@dataclass(frozen=True, eq=False)  # holds modules: compare by identity
class LoadedBevLm:
    """A checkpoint's BEVLM in eval mode, with the config it was trained with and the heads it carries."""

    name: str  # what the caller calls it ("baseline", "distilled", an ablation's name)
    model: BevLM
    config: ModelConfig
    source: Path  # the checkpoint directory
    detection: DetectionHead | None = None
    planner: PlannerHead | None = None

    @property
    def has_bev_tokens(self) -> bool:
        """Whether the LLM reads BEV tokens, so attention over them is a map on the ground plane."""
        return self.config.tokens is TokenSource.BEV

    @property
    def bev_grid(self) -> BevGrid:
        """The encoder's BEV grid (metric extent and cells)."""
        return self.config.encoder.grid

    @property
    def token_grid(self) -> BevGrid:
        """The same extent at the LLM token resolution: the grid attention maps live on."""
        if not self.has_bev_tokens:
            raise ValueError(f"{self.name} ({self.source}) reads image tokens: its attention has no BEV grid")
        rows, cols = self.model.token_grid
        return self.bev_grid.with_cells(rows, cols)

    @property
    def image_hw(self) -> tuple[int, int]:
        return self.config.encoder.image_hw

    @property
    def uses_history(self) -> bool:
        """Whether encoding takes the previous key frame's BEV (image tokens never read it)."""
        return self.config.history and self.has_bev_tokens


def load_bevlm(name: str, directory: Path, llm: LoadedLlm) -> LoadedBevLm:
    """``directory``'s BEVLM on ``llm`` (whose content hash the checkpoint must name), loaded strictly:
    every stored module, including the training heads it carries (detection, planner), must fit."""
    directory = Path(directory)
    if not directory.exists():
        raise ModelLoadError(
            f"--{name} {directory}: no such checkpoint directory (the shipped ones are in git: "
            "`git checkout checkpoints/`; or train them with scripts/train_shipped.sh)"
        )
    try:
        info = read_checkpoint_info(directory)
        config = checkpoint_model_config(info)
        # Occupancy tokens read the detection head: the BevLM is built on the instance that loads it.
        detection = DetectionHead(config.detection) if config.occupancy_tokens else None
        model = build_bevlm(config, llm, detection=detection)
        modules: dict[str, nn.Module] = dict(model.trainable_modules())
        heads: dict[str, nn.Module] = {}
        for extra in set(info.modules) - set(modules):
            head = (
                detection
                if extra == "detection" and detection is not None
                else build_head(extra, info, config)
            )
            if head is None:
                raise ModelLoadError(
                    f"--{name} {directory}: checkpoint holds module {extra!r}, which no BEVLM has"
                )
            heads[extra] = head
        if detection is not None and "detection" not in heads:
            raise ModelLoadError(
                f"--{name} {directory}: its tokens read the detection head's occupancy, which it lacks"
            )
        load_checkpoint(directory, {**modules, **heads}, llm)
    except ModelLoadError:
        raise  # already names the checkpoint
    except (CheckpointError, ConfigError) as e:
        raise ModelLoadError(f"--{name} {directory}: {e}") from e
    except (OSError, ValueError, TypeError, KeyError, RuntimeError) as e:
        # A config that validates but builds nothing sensible (torch refuses a size), or an unreadable
        # file: still the checkpoint's fault, so say which one instead of a traceback.
        raise ModelLoadError(f"--{name} {directory}: cannot load it ({type(e).__name__}: {e})") from e
    model.eval()
    for head in heads.values():
        head.eval()
    return LoadedBevLm(name, model, config, directory, heads.get("detection"), heads.get("planner"))  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)  # holds modules: compare by identity
class PlanningModel:
    """A checkpoint's encoder and planner, in eval mode, with the model config they were trained with."""

    encoder: BevEncoder
    planner: PlannerHead
    model: ModelConfig
    source: Path

    @property
    def planner_config(self) -> PlannerConfig:
        return self.planner.config


def _encoder_and_head(
    checkpoint: Path, head_name: str, why: str, hint: str = ""
) -> tuple[BevEncoder, nn.Module, ModelConfig]:
    """A checkpoint's encoder and one head, loaded strictly and alone (no LLM), in eval mode on the CPU."""
    info = read_checkpoint_info(checkpoint)
    missing = [m for m in ("encoder", head_name) if m not in info.modules]
    if missing:
        raise CheckpointError(
            f"{checkpoint}: {why} needs modules ['encoder', {head_name!r}], it lacks {missing} "
            f"(it holds {list(info.modules)}{hint})"
        )
    config = checkpoint_model_config(info)
    encoder, head = BevEncoder(config.encoder), build_head(head_name, info, config)
    assert head is not None, head_name
    load_checkpoint(checkpoint, {"encoder": encoder, head_name: head}, subset=True)
    return encoder.eval(), head.eval(), config


def load_planner(checkpoint: Path, device: torch.device | str = "cpu") -> PlanningModel:
    """Encoder + planner of a ``plan`` stage artifact; its other modules (and the LLM) are not loaded."""
    checkpoint = Path(checkpoint)
    encoder, planner, config = _encoder_and_head(
        checkpoint, "planner", "a planning evaluation", "; train the plan stage on it first"
    )
    return PlanningModel(encoder.to(device), planner.to(device), config, checkpoint)  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)  # holds modules: compare by identity
class DetectorModel:
    """A checkpoint's encoder and detection head, in eval mode, with the model config they came with."""

    encoder: BevEncoder
    head: DetectionHead
    model: ModelConfig
    source: Path


def load_detector(checkpoint: Path, device: torch.device | str = "cpu") -> DetectorModel:
    """Encoder + detection head of any stage's artifact."""
    checkpoint = Path(checkpoint)
    encoder, head, config = _encoder_and_head(checkpoint, "detection", "detection")
    return DetectorModel(encoder.to(device), head.to(device), config, checkpoint)  # type: ignore[arg-type]


def saved_llm_name(info: CheckpointInfo) -> str:
    """The LLM a checkpoint's model config names (``ModelConfig.llm``; the default when it names none)."""
    saved = info.config.get("model", {}) if isinstance(info.config, dict) else {}
    return saved.get("llm", ModelConfig().llm) if isinstance(saved, dict) else ModelConfig().llm
