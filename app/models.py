"""The two BevLMs the viewer compares, baseline and distilled, on ONE frozen LLM held in memory once.

Each comes from a checkpoint directory through ``model.assemble.load_bevlm`` (safetensors +
config.json, loaded strictly, the LLM's content hash checked). Image-token checkpoints
(``model.tokens`` = image) load too, for answering; the viewer itself needs BEV tokens to draw where
the answer looked (:func:`check_viewable`). A missing or broken checkpoint is a ModelLoadError: the
viewer never runs on random weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from model.assemble import LoadedBevLm, ModelLoadError, load_bevlm
from model.lm.llm import LoadedLlm

BASELINE, DISTILLED = "baseline", "distilled"


@dataclass(frozen=True, eq=False)
class ModelSet:
    llm: LoadedLlm
    models: dict[str, LoadedBevLm]  # BASELINE, DISTILLED in that order


def check_viewable(models: ModelSet) -> None:
    """ModelLoadError unless every model reads BEV tokens: the viewer draws attention over them on the
    ground and in the cameras, which image tokens (one grid per camera, no BEV) do not give."""
    for vm in models.models.values():
        if not vm.has_bev_tokens:
            raise ModelLoadError(
                f"--{vm.name} {vm.source}: an image-token model (model.tokens = {vm.config.tokens.value!r}); "
                "the viewer shows where an answer looked on the BEV and needs BEV-token checkpoints"
            )


def load_models(llm: LoadedLlm, checkpoints: Mapping[str, Path]) -> ModelSet:
    """Every checkpoint of ``checkpoints`` (name -> directory) on the shared ``llm``, in that order."""
    return ModelSet(llm=llm, models={name: load_bevlm(name, Path(d), llm) for name, d in checkpoints.items()})
