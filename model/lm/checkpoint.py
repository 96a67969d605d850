"""Checkpoints: a directory with ``model.safetensors`` (what was trained) and ``config.json``.

Only the modules the caller names are stored (encoder, heads, downsampler, projector, BEV marker
rows), under keys ``"<module>.<state-dict key>"``. The frozen LLM is referenced by name and content
hash, never stored. Loading is strict: every key, shape and dtype must match and every value be finite,
and the error lists what is missing, unexpected, mis-shaped, of another dtype or NaN/inf. Only
safetensors is read (no pickle anywhere); the directory is written to a temporary sibling and renamed
into place, and config.json records the sha256 of the weights file so a torn or swapped pair is caught.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from model.data.atomic import staging_dir, swap_dir
from model.lm.llm import LoadedLlm, file_sha256

FORMAT = "bevlm-checkpoint"
VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
_LIST_LIMIT = 20  # keys shown per category in a mismatch message


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded into the given modules, with the reason."""


@dataclass(frozen=True)
class LlmRef:
    name: str
    content_hash: str


@dataclass(frozen=True)
class CheckpointInfo:
    path: Path  # the checkpoint directory
    modules: tuple[str, ...]
    config: dict[str, Any]  # the caller's JSON config, as saved
    llm: LlmRef | None
    weights_sha256: str


def to_jsonable(value: Any) -> Any:
    """Dataclasses, enums, paths, tuples and torch dtypes -> plain JSON values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, torch.dtype):
        return str(value).removeprefix("torch.")
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise TypeError(f"cannot store {type(value).__name__} in a checkpoint config: {value!r}")


def save_checkpoint(
    directory: Path,
    modules: Mapping[str, nn.Module],
    config: Any = None,
    llm: LoadedLlm | LlmRef | None = None,
) -> Path:
    """Write ``modules`` (name -> module) and ``config`` (anything :func:`to_jsonable` takes) to
    ``directory``, replacing a previous checkpoint there. Returns the directory."""
    directory = Path(directory)
    if not modules:
        raise ValueError("nothing to save: no modules given")
    for name in modules:
        if not name or "." in name:
            raise ValueError(f"module name {name!r} must be non-empty and contain no '.'")
    tensors = {}
    for name, module in modules.items():
        for key, tensor in module.state_dict().items():
            # clone: safetensors refuses tensors that share storage (views, tied weights)
            tensors[f"{name}.{key}"] = tensor.detach().cpu().contiguous().clone()
    llm_ref = LlmRef(llm.name, llm.content_hash) if isinstance(llm, LoadedLlm) else llm
    return _write(directory, tensors, list(modules), llm_ref, to_jsonable(config))


def _write(
    directory: Path, tensors: dict[str, torch.Tensor], modules: list[str], llm: LlmRef | None, config: Any
) -> Path:
    """The one writer of a checkpoint directory: weights, then config.json with their sha256."""
    if directory.exists() and not (directory / CONFIG_FILE).is_file():
        raise FileExistsError(f"{directory} exists and is not a checkpoint; refusing to replace it")
    with staging_dir(directory) as tmp:
        save_file(tensors, tmp / WEIGHTS_FILE, metadata={"format": FORMAT})
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "modules": modules,
            "weights_sha256": file_sha256(tmp / WEIGHTS_FILE),
            "llm": None if llm is None else dataclasses.asdict(llm),
            "config": config,
        }
        (tmp / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        swap_dir(tmp, directory)
    return directory


def save_module_subset(source: Path, directory: Path, names: Sequence[str]) -> Path:
    """Write to ``directory`` a checkpoint holding only the modules ``names`` of the checkpoint at
    ``source``, with its LLM reference and config: the init of a stage that trains the other modules
    anew (align from a detect stage's encoder and head). The source's config and weights sha256 are
    checked as loading checks them; a name it does not hold raises :class:`CheckpointError`."""
    info = read_checkpoint_info(source)
    missing = sorted(set(names) - set(info.modules))
    if missing:
        raise CheckpointError(f"{info.path}: holds modules {sorted(info.modules)}, not {missing}")
    tensors = {k: v for k, v in load_file(_checked_weights(info)).items() if k.split(".", 1)[0] in names}
    kept = [m for m in info.modules if m in names]
    return _write(Path(directory), tensors, kept, info.llm, info.config)


def read_checkpoint_info(path: Path) -> CheckpointInfo:
    """Read config.json of a checkpoint directory (or of the directory of its model.safetensors)."""
    directory = _checkpoint_dir(Path(path))
    config_path = directory / CONFIG_FILE
    try:
        meta = json.loads(config_path.read_text(encoding="utf-8"))
    # ValueError: bad JSON, bytes that are not UTF-8, or an integer over Python's 4300-digit limit.
    except (OSError, ValueError, RecursionError) as e:
        raise CheckpointError(f"{config_path}: cannot read checkpoint config ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{config_path}: not a {FORMAT} config")
    version = meta.get("version")
    if type(version) is not int or version != VERSION:
        raise CheckpointError(f"{config_path}: version {version!r}, this code reads {VERSION}")
    modules = meta.get("modules")
    if not isinstance(modules, list) or not isinstance(meta.get("weights_sha256"), str):
        raise CheckpointError(f"{config_path}: 'modules' or 'weights_sha256' is missing")
    # The names save_checkpoint accepts; they key the weights and appear in sorted() error messages.
    names_ok = all(isinstance(m, str) and m and "." not in m for m in modules)
    if not names_ok or len(set(modules)) != len(modules):
        raise CheckpointError(f"{config_path}: 'modules' must be distinct names without '.', got {modules!r}")
    llm = meta.get("llm")
    if llm is not None and not (
        isinstance(llm, dict)
        and isinstance(llm.get("name"), str)
        and isinstance(llm.get("content_hash"), str)
    ):
        raise CheckpointError(f"{config_path}: 'llm' must be null or {{'name': str, 'content_hash': str}}")
    return CheckpointInfo(
        path=directory,
        modules=tuple(modules),
        config=meta.get("config"),
        llm=None if llm is None else LlmRef(llm["name"], llm["content_hash"]),
        weights_sha256=meta["weights_sha256"],
    )


def _checkpoint_dir(path: Path) -> Path:
    if path.is_dir():
        return path
    if path.name == WEIGHTS_FILE or path.name == CONFIG_FILE:
        return path.parent
    if path.exists():
        raise CheckpointError(
            f"refusing to load {path}: only safetensors checkpoint directories "
            f"({WEIGHTS_FILE} + {CONFIG_FILE}) are read, never pickled files (.pt, .pth, .bin, .ckpt)"
        )
    raise CheckpointError(f"{path}: no such checkpoint")


def _checked_weights(info: CheckpointInfo) -> Path:
    """The weights file of a checkpoint whose sha256 matches its config.json's."""
    weights_path = info.path / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(f"{info.path}: {WEIGHTS_FILE} is missing")
    try:
        weights_sha256 = file_sha256(weights_path)
    except OSError as e:
        raise CheckpointError(f"{weights_path}: cannot read ({e.strerror or e})") from e
    if weights_sha256 != info.weights_sha256:
        raise CheckpointError(f"{weights_path}: contents do not match the sha256 in {CONFIG_FILE}")
    return weights_path


def load_checkpoint(
    path: Path, modules: Mapping[str, nn.Module], llm: LoadedLlm | None = None, subset: bool = False
) -> CheckpointInfo:
    """Load a checkpoint into ``modules`` strictly. With ``llm``, its name and content hash must match
    the LLM the checkpoint was trained with. With ``subset``, ``modules`` may name only some of the
    checkpoint's modules (e.g. encoder + planner without the LLM-shaped projector); each named one
    still loads strictly. Raises :class:`CheckpointError` before touching any module."""
    info = read_checkpoint_info(path)
    weights_path = _checked_weights(info)
    if llm is not None:
        if info.llm is None:
            raise CheckpointError(f"{info.path}: the checkpoint names no LLM, but {llm.name} was given")
        if info.llm.content_hash != llm.content_hash:
            raise CheckpointError(
                f"{info.path}: trained with LLM {info.llm.name} (hash {info.llm.content_hash[:12]}), "
                f"but {llm.name} (hash {llm.content_hash[:12]}) is loaded"
            )
    fits = set(modules) <= set(info.modules) if subset else set(modules) == set(info.modules)
    if not fits:
        raise CheckpointError(
            f"{info.path}: holds modules {sorted(info.modules)}, the caller gave {sorted(modules)}"
        )
    try:
        tensors = load_file(weights_path)
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{weights_path}: not a valid safetensors file ({e})") from e

    if subset:
        tensors = {k: v for k, v in tensors.items() if k.split(".", 1)[0] in modules}
    expected = {f"{name}.{k}": v for name, m in modules.items() for k, v in m.state_dict().items()}
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    common = set(expected) & set(tensors)
    mismatched = sorted(
        f"{k}: checkpoint {tuple(tensors[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in common
        if tensors[k].shape != expected[k].shape
    )
    # load_state_dict would cast silently: complex -> real drops a part, float8 or int weights are not
    # what was trained.
    wrong_dtype = sorted(
        f"{k}: checkpoint {tensors[k].dtype} vs model {expected[k].dtype}"
        for k in common
        if tensors[k].dtype != expected[k].dtype
    )
    # Weights from a diverged run: every answer would come out as NaN.
    non_finite = sorted(
        k
        for k in common
        if tensors[k].dtype == expected[k].dtype
        and tensors[k].is_floating_point()
        and not bool(torch.isfinite(tensors[k]).all())
    )
    if missing or unexpected or mismatched or wrong_dtype or non_finite:
        parts = [f"{info.path}: checkpoint does not fit the model"]
        for label, items in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("shape mismatch", mismatched),
            ("dtype mismatch", wrong_dtype),
            ("non-finite values", non_finite),
        ):
            if items:
                shown = ", ".join(items[:_LIST_LIMIT]) + (
                    f", ... ({len(items)} in all)" if len(items) > _LIST_LIMIT else ""
                )
                parts.append(f"{label} ({len(items)}): {shown}")
        raise CheckpointError("\n  ".join(parts))
    for name, module in modules.items():
        prefix = f"{name}."
        module.load_state_dict(
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}, strict=True
        )
    return info
