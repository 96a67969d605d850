"""The model's configuration: what a checkpoint's ``config.json`` says the network is, and the typed
JSON <-> dataclass conversion every config in the project uses.

:class:`ModelConfig` is the one description of a BEVLM's shape (encoder, detection head, projector,
LLM, history, token source). Training writes it into every artifact; ``model.assemble`` reads it back
to build the same network. A JSON object is applied on top of dataclass defaults with
:func:`apply_overrides`: it may give any subset of the keys, nested the way the dataclasses are, and an
unknown key, a wrong type or a bad enum value is a :class:`ConfigError` naming the file and key path.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from dataclasses import dataclass
from typing import Any

from model.bev.detection import DetectionConfig
from model.bev.encoder import BevEncoderConfig
from model.lm.projector import BevLayout, Downsample, ProjectorConfig, TokenSource


class ConfigError(ValueError):
    """A config file or preset that does not fit the schema; the message names the file and key path."""


# Generous bounds on sizes a config may ask for (the paper's model: 200x200 grid, 256 channels, 6 layers,
# 928x1600 images). A checkpoint's config.json is input: without bounds, a typo such as rows = 2e6 would
# make building the model allocate memory until the machine stalls, before any shape check could run.
MAX_GRID_CELLS = 512
MAX_CHANNELS = 2048
MAX_LAYERS = 32
MAX_IMAGE_SIDE = 4096


def _check_model_sizes(model: ModelConfig) -> None:
    enc = model.encoder
    sizes = {
        "model.encoder.grid.rows": (enc.grid.rows, MAX_GRID_CELLS),
        "model.encoder.grid.cols": (enc.grid.cols, MAX_GRID_CELLS),
        "model.encoder.embed_dim": (enc.embed_dim, MAX_CHANNELS),
        "model.encoder.ffn_dim": (enc.ffn_dim, 4 * MAX_CHANNELS),
        "model.encoder.num_layers": (enc.num_layers, MAX_LAYERS),
        "model.encoder.image_hw[0]": (enc.image_hw[0], MAX_IMAGE_SIDE),
        "model.encoder.image_hw[1]": (enc.image_hw[1], MAX_IMAGE_SIDE),
        "model.projector.token_grid[0]": (model.projector.token_grid[0], MAX_GRID_CELLS),
        "model.projector.token_grid[1]": (model.projector.token_grid[1], MAX_GRID_CELLS),
        **{
            f"model.encoder.backbone.stage_channels[{i}]": (c, MAX_CHANNELS)
            for i, c in enumerate(enc.backbone.stage_channels)
        },
    }
    for key, (value, bound) in sizes.items():
        if not 1 <= value <= bound:
            raise ConfigError(f"{key} = {value} is outside [1, {bound}]")


@dataclass(frozen=True)
class ModelConfig:
    encoder: BevEncoderConfig = BevEncoderConfig()
    # ``grid`` and ``in_channels`` must equal the encoder's (checked).
    detection: DetectionConfig = DetectionConfig()
    projector: ProjectorConfig = ProjectorConfig(downsample=Downsample.MAX_POOL, token_grid=(10, 10))
    # "smollm2", "tiny", or a local Hugging Face model directory (``model.lm.llm.llm_spec_from_arg``).
    llm: str = "smollm2"
    # BEVFormer's temporal input: the previous key frame's BEV (computed from its own images, without
    # history and without gradients) aligned by ego motion. Without it the temporal self-attention
    # attends to the current queries only.
    history: bool = True
    # What the LLM reads: the BEV grid (BEVLM; ``projector`` downsamples it) or the encoder's own
    # six-camera image features before BEV fusion (the paper's I_UniAD tokens, ``model.bev.image_tokens``).
    tokens: TokenSource = TokenSource.BEV
    # Image tokens only: each camera's coarsest FPN level adaptively max-pooled to (h, w), 6*h*w tokens.
    # (3, 6) = 108 sits near the BEV path's 10x10 = 100, so the two compare at one token budget (the
    # full level at 224x400 is 7x13 per camera, 546 tokens); None: the full level, as the paper.
    image_token_grid: tuple[int, int] | None = (3, 6)
    # BEV tokens only: their prompt layout (``model.lm.projector.BevLayout``). Raster is the default so
    # that a checkpoint saved before the field existed reads as what it was trained with.
    bev_layout: BevLayout = BevLayout.RASTER
    # BEV tokens only: each token also carries the detection head's occupancy probabilities (one per
    # class, and "moving") of its cells, an explicit "what covers this place" beside the BEV features.
    # Needs the head's occupancy branch (detection.occupancy_weight > 0).
    occupancy_tokens: bool = False

    def __post_init__(self) -> None:
        enc, det = self.encoder, self.detection
        if self.tokens is TokenSource.IMAGE and self.bev_layout is not BevLayout.RASTER:
            raise ConfigError("model.bev_layout applies to BEV tokens; image tokens are laid out by camera")
        if self.occupancy_tokens and (self.tokens is not TokenSource.BEV or det.occupancy_weight <= 0):
            raise ConfigError(
                "model.occupancy_tokens needs BEV tokens and the detection head's occupancy branch "
                "(model.detection.occupancy_weight > 0)"
            )
        if det.grid != enc.grid or det.in_channels != enc.embed_dim:
            raise ConfigError(
                "model.detection.grid and in_channels must equal model.encoder.grid and embed_dim "
                f"(got grid {det.grid} vs {enc.grid}, channels {det.in_channels} vs {enc.embed_dim})"
            )
        _check_model_sizes(self)
        grid = self.image_token_grid
        if self.tokens is TokenSource.IMAGE and grid is not None:
            h, w = self.image_feature_hw
            if not (1 <= grid[0] <= h and 1 <= grid[1] <= w):
                raise ConfigError(
                    f"model.image_token_grid {list(grid)} must lie within the coarsest image features "
                    f"{h}x{w} per camera (model.encoder.image_hw {list(enc.image_hw)})"
                )

    @property
    def image_feature_hw(self) -> tuple[int, int]:
        """(h, w) per camera of the coarsest FPN level at the encoder's input size: the image tokens' map."""
        return self.encoder.backbone.level_hw(self.encoder.image_hw)[-1]


# ---------------------------------------------------------------------------------------------
# JSON <-> dataclasses


def apply_overrides(base: Any, data: Any, where: str) -> Any:
    """A copy of dataclass ``base`` with the (possibly partial, nested) dict ``data`` applied."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a JSON object for {type(base).__name__}, got {_kind(data)}")
    fields = {f.name: f for f in dataclasses.fields(base)}
    hints = typing.get_type_hints(type(base))
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown} for {type(base).__name__} (known: {sorted(fields)})"
        )
    changes = {}
    for key, value in data.items():
        current = getattr(base, key)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[key] = apply_overrides(current, value, f"{where}: {key}")
        else:
            changes[key] = _convert(hints[key], value, f"{where}: {key}")
    try:
        return dataclasses.replace(base, **changes)
    except (ValueError, TypeError) as e:  # a __post_init__ check of the result
        raise ConfigError(f"{where}: {e}") from e


def _kind(value: Any) -> str:
    return "null" if value is None else type(value).__name__


def _convert(hint: Any, value: Any, where: str) -> Any:
    """JSON value -> the annotated type (dataclasses from full or partial objects on their defaults)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(option, value, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} fits none of {hint}")
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {_kind(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected a list of {len(args)}, got {len(value)} items")
        return tuple(
            _convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if dataclasses.is_dataclass(hint):
        return apply_overrides(hint(), value, where)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        allowed = [m.value for m in hint]
        if value not in allowed:
            raise ConfigError(f"{where}: {value!r} is not one of {allowed}")
        return hint(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_kind(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {_kind(value)} {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {_kind(value)} {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_kind(value)}")
        return value
    raise ConfigError(f"{where}: unsupported config type {hint}")


def config_to_dict(config: Any) -> Any:
    """Dataclass tree -> JSON-ready dict (enums by value, tuples as lists); ``apply_overrides`` inverts it."""
    if dataclasses.is_dataclass(config):
        return {f.name: config_to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, enum.Enum):
        return config.value
    if isinstance(config, tuple | list):
        return [config_to_dict(v) for v in config]
    return config


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Key paths where two config trees differ, e.g. ``["encoder.embed_dim: 128 != 64"]``."""
    if dataclasses.is_dataclass(a) and type(a) is type(b):
        out: list[str] = []
        for f in dataclasses.fields(a):
            out += config_diff(getattr(a, f.name), getattr(b, f.name), f"{prefix}{f.name}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: {config_to_dict(a)!r} != {config_to_dict(b)!r}"]
