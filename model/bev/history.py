"""The encoder's temporal input, written once: training, evaluation, the closed loop and the viewer all
encode a key frame through these functions, so they cannot drift apart.

The rule (BEVFormer's ``obtain_history_bev`` with a queue of one): the previous key frame's BEV is
computed from that frame's own images, *without* history, in eval mode and without gradients
(:func:`history_bev`); the current frame is then encoded with it, aligned by the ego motion between the
two frames (``T_prev_ego_from_cur_ego``). A frame without a previous key frame (a scene's first) is
encoded without history. Image-token models read the current images only and never take history.

Three ways of using the rule, by what the caller has:

- :func:`encode_items`: a batch of split items, in the encoder's current mode and grad mode (training);
- :class:`FrozenBev`: a frozen encoder's features per sample token, computed once (align, plan,
  open-loop evaluation);
- :class:`KeyFrameBev`: one BevLM's BEV per sample token with a cache of the no-history BEVs (the viewer's
  worker and the QA evaluation), so stepping through a scene encodes each frame's own BEV once.

The closed loop, which renders its frames instead of reading them, calls :func:`history_bev` itself.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Protocol

import torch
from torch import Tensor, nn

from model.bev.augment import transform_batch, transform_motion
from model.bev.encoder import BevEncoder, BevEncoderOutput
from model.bev.inputs import CameraBatch, ego_motion, samples_to_batch
from model.data.sample import Sample
from model.data.split import SplitItem, TrainSplit


@contextlib.contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """``module`` in eval mode for the block, then back to the mode it had."""
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


@torch.no_grad()
def history_bev(encoder: nn.Module, batch: CameraBatch) -> Tensor:
    """(B, C, rows, cols) a frame's BEV as the *next* frame's temporal input: its own images, no history,
    eval mode, no gradients."""
    with eval_mode(encoder):
        return encoder(batch)


def encode_items(
    encoder: BevEncoder,
    split: TrainSplit,
    items: list[SplitItem],
    image_hw: tuple[int, int],
    history: bool,
    device: torch.device,
) -> Tensor:
    """BEV features (B, C, rows, cols) of ``items`` in the encoder's current mode and grad mode.

    With ``history``, items with a previous key frame take its :func:`history_bev` aligned by ego
    motion; the items with and without one are encoded as two batches."""
    return encode_items_full(encoder, split, items, image_hw, history, device).bev


def encode_items_full(
    encoder: BevEncoder,
    split: TrainSplit,
    items: list[SplitItem],
    image_hw: tuple[int, int],
    history: bool,
    device: torch.device,
    T_aug_from_ego: Tensor | None = None,
) -> BevEncoderOutput:
    """As :func:`encode_items`, with the current frames' depth logits (the detect stage's pixel loss);
    ``image_features`` is left empty (the two batches' features are not needed together).

    ``T_aug_from_ego`` (B, 4, 4), one per item (``model.bev.augment``): each item, and its previous key
    frame, is encoded in that augmented ego frame instead of its own."""
    samples = [split.sample(item.token) for item in items]

    def cameras(indices: list[int], frames: list[Sample]) -> CameraBatch:
        batch = samples_to_batch(frames, image_hw).to(device)
        return batch if T_aug_from_ego is None else transform_batch(batch, T_aug_from_ego[indices])

    if not history:
        out = encoder.encode(cameras(list(range(len(items))), samples))
        return BevEncoderOutput(bev=out.bev, image_features=[], depth_logits=out.depth_logits)
    with_prev = [i for i, item in enumerate(items) if item.prev_token is not None]
    without = [i for i, item in enumerate(items) if item.prev_token is None]
    bevs: list[Tensor | None] = [None] * len(items)
    depths: list[Tensor | None] = [None] * len(items)

    def scatter(indices: list[int], out: BevEncoderOutput) -> None:
        for j, i in enumerate(indices):
            bevs[i] = out.bev[j]
            depths[i] = None if out.depth_logits is None else out.depth_logits[j]

    if without:
        scatter(without, encoder.encode(cameras(without, [samples[i] for i in without])))
    if with_prev:
        prevs = [split.sample(items[i].prev_token) for i in with_prev]  # type: ignore[arg-type]
        prev_bev = history_bev(encoder, cameras(with_prev, prevs))  # (b, C, rows, cols)
        motion = torch.stack([ego_motion(p, samples[i]) for p, i in zip(prevs, with_prev, strict=True)])
        motion = motion.to(device)
        if T_aug_from_ego is not None:
            motion = transform_motion(motion, T_aug_from_ego[with_prev])
        batch = cameras(with_prev, [samples[i] for i in with_prev])
        scatter(with_prev, encoder.encode(batch, prev_bev=prev_bev, T_prev_ego_from_cur_ego=motion))
    depth = None if depths[0] is None else torch.stack(depths)  # type: ignore[arg-type]
    return BevEncoderOutput(bev=torch.stack(bevs), image_features=[], depth_logits=depth)  # type: ignore[arg-type]


def encode_image_items(
    encoder: BevEncoder,
    split: TrainSplit,
    items: list[SplitItem],
    image_hw: tuple[int, int],
    device: torch.device,
) -> Tensor:
    """The coarsest FPN level (B, 6, C, h, w) of ``items``' cameras: what image tokens are made of
    (``BevLM.encode`` for image tokens). The backbone reads the current images only: no history."""
    samples = [split.sample(item.token) for item in items]
    return encoder.image_features(samples_to_batch(samples, image_hw).to(device).images)[-1]


class FrozenBev:
    """A frozen encoder's BEV per sample token, computed once (eval mode, no grad) and kept. With
    ``image_tokens`` it keeps the image-token features instead (:func:`encode_image_items`), so either
    kind feeds ``BevLM.tokens``."""

    def __init__(
        self,
        encoder: BevEncoder,
        split: TrainSplit,
        image_hw: tuple[int, int],
        history: bool,
        device: torch.device,
        cache: bool,
        image_tokens: bool = False,
    ):
        self.encoder, self.split, self.device, self.cache = encoder, split, device, cache
        self.image_hw, self.history, self.image_tokens = image_hw, history, image_tokens
        self._store: dict[str, Tensor] = {}

    def _encode(self, items: list[SplitItem]) -> Tensor:
        if self.image_tokens:
            return encode_image_items(self.encoder, self.split, items, self.image_hw, self.device)
        return encode_items(self.encoder, self.split, items, self.image_hw, self.history, self.device)

    @torch.no_grad()
    def get(self, items: list[SplitItem]) -> Tensor:
        missing = [item for item in items if item.token not in self._store]
        if missing:
            with eval_mode(self.encoder):
                bev = self._encode(missing)
            if not self.cache:
                fresh = {item.token: bev[j] for j, item in enumerate(missing)}
                return torch.stack([fresh[item.token] for item in items])
            for j, item in enumerate(missing):
                self._store[item.token] = bev[j]
        return torch.stack([self._store[item.token] for item in items])


class BevCache(Protocol):
    """Where :class:`KeyFrameBev` keeps the no-history BEVs by sample token: a dict (unbounded, the
    evaluation) or the viewer's byte-bounded cache shared by its models."""

    def get(self, token: str) -> Tensor | None: ...

    def put(self, token: str, bev: Tensor) -> None: ...


class DictBevCache:
    """Every no-history BEV kept: an evaluation pass asks about a split once."""

    def __init__(self) -> None:
        self._bevs: dict[str, Tensor] = {}

    def get(self, token: str) -> Tensor | None:
        return self._bevs.get(token)

    def put(self, token: str, bev: Tensor) -> None:
        self._bevs[token] = bev


class KeyFrameBev:
    """One BevLM's encoder features of single key frames by sample token, with the history rule.

    ``encode`` is ``BevLM.encode`` (BEV features, or image features for image tokens), ``encoder`` the
    module it runs (for :func:`history_bev`), ``load_sample`` reads a sample by token. The no-history
    BEVs go into ``cache`` (default: all kept), since the next frame needs this one's. Not thread-safe
    beyond what ``cache`` is: one caller thread (the viewer's model worker, the evaluation loop)."""

    def __init__(
        self,
        encode: Callable[..., Tensor],
        encoder: nn.Module,
        load_sample: Callable[[str], Sample],
        image_hw: tuple[int, int],
        history: bool,
        cache: BevCache | None = None,
    ) -> None:
        self._encode, self._encoder, self._load = encode, encoder, load_sample
        self.image_hw, self.history = image_hw, history
        self._own: BevCache = cache if cache is not None else DictBevCache()

    @torch.no_grad()
    def features(self, sample: Sample) -> Tensor:
        """(1, C, rows, cols) BEV of ``sample`` (image tokens: (1, 6, C, h, w) image features)."""
        batch = samples_to_batch([sample], self.image_hw)
        if self.history and sample.prev_token:
            prev = self._load(sample.prev_token)
            return self._encode(
                batch, prev_bev=self.own(prev), T_prev_ego_from_cur_ego=ego_motion(prev, sample)
            )
        if self.history:
            return self.own(sample, batch)
        return self._encode(batch)

    def own(self, sample: Sample, batch: CameraBatch | None = None) -> Tensor:
        """(1, C, rows, cols) ``sample``'s :func:`history_bev`, cached."""
        hit = self._own.get(sample.token)
        if hit is not None:
            return hit
        bev = history_bev(
            self._encoder, batch if batch is not None else samples_to_batch([sample], self.image_hw)
        )
        self._own.put(sample.token, bev)
        return bev
