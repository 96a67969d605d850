"""The two BevLMs the viewer compares, baseline and distilled, on ONE frozen LLM held in memory once.

Each comes from a checkpoint directory (``model.lm.checkpoint``: safetensors + config.json, loaded
strictly, the LLM's content hash checked). Image-token checkpoints (``model.tokens`` = image) load here
too, for answering; the viewer itself needs BEV tokens to draw where the answer looked
(:func:`check_viewable`). Before training has produced them (issue 4) a missing
directory is not fatal: the model is built from the default ``ModelConfig`` with seeded random weights
and :attr:`ModelSet.banner` says so, so the viewer can be tried end to end on day one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.bev.detection import DetectionHead
from model.bev.encoder import BevEncoder
from model.bev.planner import PlannerHead
from model.data.geometry import BevGrid
from model.lm.bevlm import BevLM
from model.lm.checkpoint import CheckpointError, load_checkpoint, read_checkpoint_info
from model.lm.llm import LoadedLlm
from model.lm.projector import TokenSource
from model.train.config import ConfigError, ModelConfig, PlanConfig, apply_overrides, tiny_preset
from model.train.stages import bevlm_config

BASELINE, DISTILLED = "baseline", "distilled"
MODEL_NAMES: tuple[str, str] = (BASELINE, DISTILLED)
UNTRAINED_BANNER = "untrained weights — run training (issue 4)"
# Different seeds for the two fallbacks, so that the compare view is not trivially all zeros.
_FALLBACK_SEEDS = {BASELINE: 0, DISTILLED: 1}


class ModelLoadError(ValueError):
    """A checkpoint that exists but cannot be used; the message names the directory and the reason."""


@dataclass(frozen=True, eq=False)  # holds a module: compare by identity
class ViewerModel:
    name: str  # "baseline" or "distilled"
    model: BevLM
    config: ModelConfig
    trained: bool
    source: str  # the checkpoint directory, or how the random weights were made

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


@dataclass(frozen=True, eq=False)
class ModelSet:
    llm: LoadedLlm
    models: dict[str, ViewerModel]  # BASELINE, DISTILLED in that order
    warnings: tuple[str, ...]

    @property
    def untrained(self) -> list[str]:
        return [name for name, m in self.models.items() if not m.trained]

    @property
    def banner(self) -> str | None:
        """One line for the GUI when any model runs on random weights, else None."""
        if not self.untrained:
            return None
        return f"{' and '.join(self.untrained)}: {UNTRAINED_BANNER}"


def check_viewable(models: ModelSet) -> None:
    """ModelLoadError unless every model reads BEV tokens: the viewer draws attention over them on the
    ground and in the cameras, which image tokens (one grid per camera, no BEV) do not give."""
    for vm in models.models.values():
        if not vm.has_bev_tokens:
            raise ModelLoadError(
                f"--{vm.name} {vm.source}: an image-token model (model.tokens = {vm.config.tokens.value!r}); "
                "the viewer shows where an answer looked on the BEV and needs BEV-token checkpoints"
            )


def tiny_model_config() -> ModelConfig:
    """The training code's ``tiny`` preset model (seconds on a CPU; tests and quick tries)."""
    return tiny_preset().model


def build_bevlm(config: ModelConfig, llm: LoadedLlm) -> BevLM:
    """Encoder + downsampler + projector on ``llm``, shaped as training shapes them (``bevlm_config``),
    with weights from the current RNG."""
    return BevLM(BevEncoder(config.encoder), llm, bevlm_config(config))


def load_models(
    llm: LoadedLlm,
    checkpoints: Mapping[str, Path],
    fallback_config: ModelConfig,
    required: frozenset[str] = frozenset(),
) -> ModelSet:
    """Build ``checkpoints`` (name -> directory) on the shared ``llm``.

    A missing directory falls back to ``fallback_config`` with seeded random weights and a warning,
    unless its name is in ``required`` (the user typed the path): then ModelLoadError. A directory
    that exists but does not load is always a ModelLoadError.
    """
    models: dict[str, ViewerModel] = {}
    warnings: list[str] = []
    for name, directory in checkpoints.items():
        directory = Path(directory)
        if directory.exists():
            models[name] = _from_checkpoint(name, directory, llm)
            continue
        if name in required:
            raise ModelLoadError(
                f"--{name} {directory}: no such checkpoint directory (the shipped ones are in git: "
                "`git checkout checkpoints/`; or train them with scripts/train_shipped.sh)"
            )
        seed = _FALLBACK_SEEDS.get(name, len(models))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = build_bevlm(fallback_config, llm)
        model.eval()
        source = f"random init (seed {seed}); no checkpoint at {directory}"
        models[name] = ViewerModel(name, model, fallback_config, trained=False, source=source)
        warnings.append(f"warning: {name}: {directory} does not exist; using {UNTRAINED_BANNER}")
    return ModelSet(llm=llm, models=models, warnings=tuple(warnings))


def _from_checkpoint(name: str, directory: Path, llm: LoadedLlm) -> ViewerModel:
    try:
        info = read_checkpoint_info(directory)
        config = _model_config(info.config, directory)
        model = build_bevlm(config, llm)
        modules: dict[str, nn.Module] = dict(model.trainable_modules())
        # The checkpoint may carry the training heads too; loading is strict, so build them to fit.
        for extra in set(info.modules) - set(modules):
            modules[extra] = _head(extra, config, info.config, directory)
        load_checkpoint(directory, modules, llm)
    except ModelLoadError:
        raise  # already names the checkpoint
    except (CheckpointError, ConfigError) as e:
        raise ModelLoadError(f"--{name} {directory}: {e}") from e
    except (OSError, ValueError, TypeError, KeyError, RuntimeError) as e:
        # A config that validates but builds nothing sensible (torch refuses a size), or an unreadable
        # file: still the checkpoint's fault, so say which one instead of a traceback.
        raise ModelLoadError(f"--{name} {directory}: cannot load it ({type(e).__name__}: {e})") from e
    model.eval()
    return ViewerModel(name, model, config, trained=True, source=str(directory))


def _model_config(saved: Any, directory: Path) -> ModelConfig:
    """The ModelConfig in a checkpoint's config: a whole TrainConfig (key "model") or a ModelConfig."""
    where = f"{directory}/config.json"
    if isinstance(saved, dict) and isinstance(saved.get("model"), dict):
        return apply_overrides(ModelConfig(), saved["model"], f"{where}: config.model")
    if isinstance(saved, dict) and "encoder" in saved:
        return apply_overrides(ModelConfig(), saved, f"{where}: config")
    raise ModelLoadError(f"{where}: the config holds no model section (expected 'model' or 'encoder' keys)")


def _head(module: str, config: ModelConfig, saved: Any, directory: Path) -> nn.Module:
    if module == "detection":
        return DetectionHead(config.detection)
    if module == "planner":
        plan = saved.get("plan", {}) if isinstance(saved, dict) else {}
        plan_config = apply_overrides(PlanConfig(), plan, f"{directory}/config.json: config.plan")
        return PlannerHead(plan_config.planner)
    raise ModelLoadError(f"{directory}: checkpoint holds module {module!r}, which the viewer cannot build")
