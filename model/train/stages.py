"""The training stages: what each one builds, trains, measures and exports.

=========  ==================================================  =========================  ============
stage      trains                                              loss                       --init
=========  ==================================================  =========================  ============
detect     backbone + BEV encoder + detection head             detection                  (none)
align      downsampler (image tokens: image tokenizer) +       LLM cross-entropy (QA)     detect
           projector + <bev>/</bev> rows
distill    encoder + detection head (lr), projector (lr)       CE + detection, equal w.   align
rand-aux   as distill, plus a random decoder in the LLM's      CE + detection             detect/align
           place (trained)
plan       planning head on the frozen BEV                     L1 on 6 waypoints          align/distill
=========  ==================================================  =========================  ============

Every stage's artifact is a ``model.lm.checkpoint`` directory (``model.safetensors`` + ``config.json``)
with modules named ``encoder``, ``detection``, ``downsampler`` (or ``image_tokenizer`` when
``model.tokens`` is image), ``projector``, ``bev_markers``, ``planner`` (those it has); its config is
the run's whole :class:`TrainConfig` (keys ``model``, ``plan``...) plus ``provenance`` (stage, data,
init chain, command, steps, samples/s). ``plan`` keeps the modules of its init, so ``plan`` on the
align output is the viewer's *baseline* and ``plan`` on the distill output its *distilled* model.

The encoder's temporal input, wherever it is used (training, caching, validation), is the one rule of
``model.bev.history``; every module is built from the model config by ``model.assemble``.

Image tokens (``model.tokens`` = image, the paper's I_UniAD tokens) are trained by align only: the
frozen encoder's coarsest FPN level per sample takes the BEV's place (cached the same way), and the
image tokenizer's camera embedding trains with the projector. Distill and rand-aux train the encoder
through BEV tokens and refuse the setting.
"""

from __future__ import annotations

import copy
import math
import random
import shutil
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from transformers import AutoModelForCausalLM

from model.assemble import build_bevlm
from model.bev.augment import random_ego_transform, transform_box
from model.bev.depth import PixelTargets, pixel_loss, sample_pixel_targets, stack_targets
from model.bev.detection import DetectionHead, DetectionOutput, build_targets, detection_loss
from model.bev.encoder import BevEncoder
from model.bev.history import FrozenBev, encode_items, encode_items_full, eval_mode
from model.bev.planner import (
    PlannerHead,
    PlanTarget,
    l2_errors,
    plan_targets,
    planning_loss,
    planning_metrics,
)
from model.config import ConfigError, ModelConfig, apply_overrides, config_diff
from model.data.atomic import staging_dir
from model.data.drivelm import QA_CATEGORIES
from model.data.existence_query import parse_existence_question
from model.data.split import QAPair, SplitItem, TrainSplit, select_qa, spread
from model.data.world.questions import SceneObject, frame_objects, view_sectors
from model.lm.bevlm import AnswerLoss, BevLM
from model.lm.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    CheckpointInfo,
    LlmRef,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
)
from model.lm.llm import LoadedLlm, llm_spec_from_arg, load_llm, state_dict_sha256
from model.lm.projector import TokenSource
from model.train.config import TrainConfig, ValConfig
from model.train.knockout import choose_knockout, choose_swap, knocked_out, swapped
from model.train.loop import DistContext, ParamGroup, StepLoss

STAGES: tuple[str, ...] = ("detect", "align", "distill", "rand-aux", "plan")
PROJECTOR_MODULES = ("downsampler", "projector", "bev_markers")  # of a BEV-token model


# ---------------------------------------------------------------------------------------------
# Building blocks


def _encoding(model: ModelConfig) -> tuple[tuple[int, int], bool]:
    """(image_hw, history): how ``model.bev.history`` encodes a key frame for this model."""
    return model.encoder.image_hw, model.history


def _frozen_bev(
    encoder: BevEncoder, split: TrainSplit, model: ModelConfig, device: torch.device, cache: bool
) -> FrozenBev:
    """The frozen encoder's BEV (image-token models: its image features) per sample."""
    return FrozenBev(
        encoder, split, *_encoding(model), device, cache, image_tokens=model.tokens is TokenSource.IMAGE
    )


def _named(prefix: str, module: nn.Module) -> list[tuple[str, nn.Parameter]]:
    return [(f"{prefix}.{n}", p) for n, p in module.named_parameters() if p.requires_grad]


def _freeze(module: nn.Module) -> None:
    module.requires_grad_(False)
    module.eval()


def per_sample_detection(pred: DetectionOutput, samples_boxes: list, head: DetectionHead) -> list:
    """Each sample's own detection losses (the batch loss normalises by the batch's peaks)."""
    losses = []
    for i, boxes in enumerate(samples_boxes):
        targets = build_targets([boxes], head.config)
        occupancy = pred.occupancy[i : i + 1] if pred.occupancy is not None else None
        one = DetectionOutput(pred.heatmap[i : i + 1], pred.regression[i : i + 1], occupancy)
        losses.append(detection_loss(one, targets, head.config))
    return losses


def load_llm_for(model: ModelConfig) -> LoadedLlm:
    return load_llm(llm_spec_from_arg(model.llm))


# ---------------------------------------------------------------------------------------------
# Init checkpoints


def read_init(path: Path, config: TrainConfig, stage: str, needs: tuple[str, ...]) -> CheckpointInfo:
    """The --init artifact: it must hold ``needs`` and have been trained with this run's encoder,
    detection head and history setting, and with its projector and LLM when it has a projector that
    this stage keeps (all but rand-aux)."""
    info = read_checkpoint_info(path)
    missing = [m for m in needs if m not in info.modules]
    if missing:
        raise ConfigError(f"{stage}: --init {path} lacks modules {missing} (it holds {list(info.modules)})")
    saved = info.config if isinstance(info.config, dict) else {}
    train_saved = {k: v for k, v in saved.items() if k != "provenance"}
    init_config = apply_overrides(TrainConfig(), train_saved, f"{path}/{CONFIG_FILE}: config")
    keys = ["encoder", "detection", "history"]
    if "projector" in info.modules and stage != "rand-aux":
        keys += ["projector", "llm", "tokens", "image_token_grid", "occupancy_tokens"]
    diffs = [
        d
        for key in keys
        for d in config_diff(getattr(init_config.model, key), getattr(config.model, key), f"model.{key}.")
    ]
    if diffs:
        raise ConfigError(f"{stage}: --init {path} was trained with another model config: {'; '.join(diffs)}")
    return info


def provenance_chain(init: CheckpointInfo | None) -> list[dict]:
    if init is None:
        return []
    saved = init.config.get("provenance", {}) if isinstance(init.config, dict) else {}
    return [*saved.get("chain", []), {k: v for k, v in saved.items() if k != "chain"}]


def export_artifact(
    out: Path, modules: dict[str, nn.Module], config: dict, llm: LoadedLlm | LlmRef | None
) -> None:
    """Write ``OUT/model.safetensors`` + ``OUT/config.json`` beside the run's other files.

    ``save_checkpoint`` replaces whole directories, so the pair is written to a temporary sibling and
    the two files are moved in: weights first, then the config holding their sha256, so a reader never
    pairs a new config with old weights unnoticed."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob(".export-*"), *out.glob(".export.tmp-*")]:  # a process killed while exporting
        shutil.rmtree(stale, ignore_errors=True)
    with staging_dir(out / "export") as tmp:
        save_checkpoint(tmp / "artifact", modules, config=config, llm=llm)
        (out / CONFIG_FILE).unlink(missing_ok=True)
        for name in (WEIGHTS_FILE, CONFIG_FILE):
            (tmp / "artifact" / name).replace(out / name)


# ---------------------------------------------------------------------------------------------
# Stages


class _StageBase:
    name: str
    items: list[SplitItem]

    def __init__(self, config: TrainConfig, split: TrainSplit, ctx: DistContext) -> None:
        self.config, self.split, self.ctx, self.device = config, split, ctx, ctx.device

    @property
    def num_items(self) -> int:
        return len(self.items)

    def _items(self, slots) -> list[SplitItem]:
        return [self.items[s.index] for s in slots]


class DetectStage(_StageBase):
    """Backbone + BEV encoder + detection head from scratch on every sample of the split."""

    name = "detect"

    def __init__(
        self, config: TrainConfig, split: TrainSplit, ctx: DistContext, init: CheckpointInfo | None
    ) -> None:
        super().__init__(config, split, ctx)
        self.encoder = BevEncoder(config.model.encoder).to(self.device)
        self.detection = DetectionHead(config.model.detection).to(self.device)
        self.init = init
        if init is not None:  # continue from an earlier detect run
            load_checkpoint(init.path, {"encoder": self.encoder, "detection": self.detection})
        self.items = split.items
        self.llm_ref: LoadedLlm | LlmRef | None = None
        self._targets: dict[str, PixelTargets] = {}

    def param_groups(self) -> list[ParamGroup]:
        optim = self.config.detect.optim
        return [
            ParamGroup(
                "encoder",
                _named("encoder", self.encoder) + _named("detection", self.detection),
                optim.lr,
                optim.weight_decay,
            )
        ]

    def state_modules(self) -> dict[str, nn.Module]:
        return {"encoder": self.encoder, "detection": self.detection}

    export_modules = state_modules

    def train_mode(self) -> None:
        self.encoder.train()
        self.detection.train()

    def loss(self, slots) -> StepLoss:
        items = self._items(slots)
        boxes = [self.split.sample(i.token).boxes for i in items]
        T_aug_from_ego = None
        augment = self.config.detect.augment
        if augment is not None:
            # Seeded by the sample's stream position, so a resumed run draws the same frames.
            frames = [
                random_ego_transform(augment, np.random.default_rng([self.config.seed, slot.position]))
                for slot in slots
            ]
            boxes = [tuple(transform_box(b, T) for b in bs) for bs, T in zip(boxes, frames, strict=True)]
            T_aug_from_ego = torch.from_numpy(np.stack(frames)).float()  # (B, 4, 4)
        out = encode_items_full(
            self.encoder, self.split, items, *_encoding(self.config.model), self.device, T_aug_from_ego
        )
        losses = per_sample_detection(self.detection(out.bev), boxes, self.detection)
        total = torch.stack([loss.total for loss in losses]).sum()
        parts = {
            "heatmap": sum(float(x.heatmap.detach()) for x in losses),
            "regression": sum(float(x.regression.detach()) for x in losses),
        }
        if self.detection.occupancy is not None:
            parts["occupancy"] = sum(float(x.occupancy.detach()) for x in losses if x.occupancy is not None)
        weight = self.config.detect.depth_weight
        if weight > 0:
            if out.depth_logits is None:
                raise ConfigError("detect.depth_weight > 0 needs model.encoder.depth_bins > 0")
            targets = stack_targets([self._pixel_targets(item) for item in items])
            depth, cls = pixel_loss(out.depth_logits, targets, self.config.model.encoder.depth_bins)
            # Per sample like the detection sum above, so the two keep their ratio at any batch size.
            total = total + weight * len(items) * (depth + cls)
            parts |= {"depth": float(depth.detach()), "pixel_class": float(cls.detach())}
        return StepLoss(total=total, parts={"loss": float(total.detach()), **parts})

    def _pixel_targets(self, item: SplitItem) -> PixelTargets:
        """The sample's LiDAR depth and class targets, computed once (they do not change)."""
        cached = self._targets.get(item.token)
        if cached is None:
            cached = pixel_targets(self.split.sample(item.token), self.config.model)
            self._targets[item.token] = cached
        return cached

    @torch.no_grad()
    def validate(self, split: TrainSplit, val: ValConfig) -> dict[str, float]:
        return validate_detection(
            self.encoder,
            self.detection,
            split,
            spread(split.items, val.max_samples),
            self.config.model,
            self.device,
        )


def pixel_targets(sample, model: ModelConfig) -> PixelTargets:
    """LiDAR depth/class targets of ``sample`` on the encoder's finest FPN level."""
    enc = model.encoder
    return sample_pixel_targets(
        sample,
        enc.image_hw,
        enc.backbone.level_strides[0],
        enc.backbone.level_hw(enc.image_hw)[0],
        enc.depth_range,
        enc.depth_bins,
    )


def validate_detection(
    encoder: BevEncoder,
    head: DetectionHead,
    split: TrainSplit,
    items: list[SplitItem],
    model: ModelConfig,
    device,
) -> dict[str, float]:
    heat, reg, occ, depth, cls = [], [], [], [], []
    with eval_mode(encoder), eval_mode(head), torch.no_grad():
        for item in items:
            out = encode_items_full(encoder, split, [item], *_encoding(model), device)
            (loss,) = per_sample_detection(head(out.bev), [split.sample(item.token).boxes], head)
            heat.append(float(loss.heatmap))
            reg.append(float(loss.regression))
            if loss.occupancy is not None:
                occ.append(float(loss.occupancy))
            if out.depth_logits is not None:
                targets = pixel_targets(split.sample(item.token), model)
                d, c = pixel_loss(out.depth_logits, targets, model.encoder.depth_bins)
                depth.append(float(d))
                cls.append(float(c))
    return {
        "det_heatmap": float(np.mean(heat)),
        "det_regression": float(np.mean(reg)),
        "det_loss": float(np.mean(heat) + np.mean(reg)),  # CenterPoint's two terms: comparable across runs
        **({"det_occupancy": float(np.mean(occ))} if occ else {}),
        **({"det_depth": float(np.mean(depth)), "det_pixel_class": float(np.mean(cls))} if depth else {}),
        "det_samples": len(items),
    }


class _QAStage(_StageBase):
    """Shared by align, distill and rand-aux: a BevLM (without its own encoder) and a BEV source."""

    categories: tuple[str, ...]
    max_qa: int | None
    answer_loss: AnswerLoss
    balance_yes_no: bool
    existence_only: bool
    sector_knockout: float  # probability per sample of a knock-out (model.train.knockout)
    sector_swap: float  # probability per sample of a swap, where no knock-out was drawn
    donor_bev: FrozenBev | None  # where a swap's donor BEV comes from (None: no swaps)

    def __init__(self, config: TrainConfig, split: TrainSplit, ctx: DistContext) -> None:
        super().__init__(config, split, ctx)
        self._objects: dict[str, list[SceneObject]] = {}  # by sample token
        self._donors_by_scene: dict[str, list[str]] = {}  # scene token -> other scenes' sample tokens

    def _pairs(self, item: SplitItem) -> tuple[QAPair, ...]:
        """The QA this stage trains on: the sample's in ``categories``, only its existence questions
        with ``existence_only``."""
        pairs = item.qa_in(self.categories)
        if self.existence_only:
            pairs = tuple(p for p in pairs if parse_existence_question(p.question) is not None)
        return pairs

    def _qa_items(self, split: TrainSplit) -> list[SplitItem]:
        items = [item for item in split.with_qa(self.categories) if self._pairs(item)]
        if not items and self.existence_only:
            raise ConfigError(f"{self.name}: no sample of {split.root} has an existence question")
        return items

    def _qa_loss(
        self, bevlm: BevLM, bev: Tensor, items: list[SplitItem], slots
    ) -> tuple[list[Tensor], int, dict[str, int]]:
        """Per-sample mean CE over each sample's packed QA (``BevLM.tokens``' input: BEV (B, C, H, W) or
        image features (B, 6, C, h, w)); the QA count; and how many samples had a sector knocked out and
        how many swapped."""
        losses, n_qa, counts = [], 0, {"knockouts": 0, "swaps": 0}
        for j, (item, slot) in enumerate(zip(items, slots, strict=True)):
            pairs = select_qa(
                self._pairs(item),
                self.max_qa,
                self.config.seed,
                slot.epoch,
                item.token,
                balance_yes_no=self.balance_yes_no,
            )
            tokens = bevlm.tokens(bev[j : j + 1])  # (1, N, hidden)
            tokens, pairs, kind = self._counterfactual(bevlm, item, tokens, pairs, slot.epoch)
            if kind is not None:
                counts[kind] += 1
            questions, answers = [[p.question for p in pairs]], [[p.answer for p in pairs]]
            losses.append(bevlm.loss(tokens, questions, answers, self.answer_loss))
            n_qa += len(pairs)
        return losses, n_qa, counts

    def _counterfactual(
        self, bevlm: BevLM, item: SplitItem, tokens: Tensor, pairs: list[QAPair], epoch: int
    ) -> tuple[Tensor, list[QAPair], str | None]:
        """The sample's tokens (1, N, hidden) and QA after a knock-out or a swap, if one is drawn, and
        which ("knockouts" / "swaps" / None)."""
        swaps = self.sector_swap if self.donor_bev is not None else 0.0
        if bevlm.downsampler is None or max(self.sector_knockout, swaps) <= 0:  # image tokens: no sectors
            return tokens, pairs, None
        rows, cols = bevlm.downsampler.token_grid
        token_grid = self.config.model.encoder.grid.with_cells(rows, cols)
        sectors = view_sectors(self.split.sample(item.token))
        rng = random.Random(f"{self.config.seed}/knockout/{epoch}/{item.token}")
        knockout = choose_knockout(pairs, sectors, token_grid, self.sector_knockout, rng)
        if knockout is not None:
            return *knocked_out(tokens, pairs, knockout), "knockouts"
        if swaps <= 0:
            return tokens, pairs, None
        rng = random.Random(f"{self.config.seed}/swap/{epoch}/{item.token}")
        swap = choose_swap(pairs, sectors, token_grid, swaps, rng, self._donors(item), self._objects_of)
        if swap is None:
            return tokens, pairs, None
        donor_tokens = bevlm.tokens(self.donor_bev.get([self.split.item(swap.donor_token)]))
        return *swapped(tokens, donor_tokens, pairs, swap), "swaps"

    def _donors(self, item: SplitItem) -> list[str]:
        """The key frames a swap may take a view from: other scenes' (a neighbouring frame of the same
        scene shares most of its BEV), or the scene's other frames where the split has one scene."""
        if item.scene_token not in self._donors_by_scene:
            other = [i.token for i in self.items if i.scene_token != item.scene_token]
            self._donors_by_scene[item.scene_token] = other
        other = self._donors_by_scene[item.scene_token]
        return other if other else [i.token for i in self.items if i.token != item.token]

    def _objects_of(self, token: str) -> list[SceneObject]:
        """A key frame's annotations as the existence questions read them (kept: donors repeat)."""
        if token not in self._objects:
            sample = self.split.sample(token)
            self._objects[token] = frame_objects(sample, view_sectors(sample), {})
        return self._objects[token]


class AlignStage(_QAStage):
    """Projector + <bev>/</bev> rows on QA of ``align.categories``; encoder and LLM frozen."""

    name = "align"

    def __init__(
        self, config: TrainConfig, split: TrainSplit, ctx: DistContext, init: CheckpointInfo
    ) -> None:
        super().__init__(config, split, ctx)
        self.init = init
        self.llm = load_llm_for(config.model)
        self.encoder = BevEncoder(config.model.encoder)
        self.detection = DetectionHead(config.model.detection)
        self.bevlm = build_bevlm(config.model, self.llm, with_encoder=False, detection=self.detection)
        loaded = {"encoder": self.encoder, "detection": self.detection}
        has_projector = "projector" in init.modules  # re-aligning an aligned model
        if has_projector:
            loaded.update(self.bevlm.trainable_modules())
        load_checkpoint(init.path, loaded, self.llm if has_projector else None)
        self.encoder.to(self.device)
        self.detection.to(self.device)
        self.bevlm.to(self.device)
        _freeze(self.encoder)
        _freeze(self.detection)
        self.bev = _frozen_bev(self.encoder, split, config.model, self.device, config.align.cache_bev)
        self.categories = config.align.categories
        self.max_qa = config.align.max_qa_per_sample
        self.answer_loss, self.balance_yes_no = config.align.answer_loss, config.align.balance_yes_no
        self.existence_only = config.align.existence_only
        self.sector_knockout = config.align.sector_knockout
        self.sector_swap, self.donor_bev = config.align.sector_swap, self.bev
        self.items = self._qa_items(split)
        self.llm_ref = self.llm

    def param_groups(self) -> list[ParamGroup]:
        optim = self.config.align.optim
        # The BevLM has no encoder here: its trainable modules are the token path alone.
        params = [p for name, module in self.bevlm.trainable_modules().items() for p in _named(name, module)]
        return [ParamGroup("projector", params, optim.lr, optim.weight_decay)]

    def state_modules(self) -> dict[str, nn.Module]:
        return dict(self.bevlm.trainable_modules())

    def export_modules(self) -> dict[str, nn.Module]:
        return {"encoder": self.encoder, "detection": self.detection, **self.bevlm.trainable_modules()}

    def train_mode(self) -> None:
        self.bevlm.train()

    def loss(self, slots) -> StepLoss:
        items = self._items(slots)
        losses, n_qa, counts = self._qa_loss(self.bevlm, self.bev.get(items), items, slots)
        total = torch.stack(losses).sum()
        parts = {
            "loss": float(total.detach()),
            "qa_per_sample": float(n_qa),
            **{k: float(v) for k, v in counts.items()},
        }
        return StepLoss(total=total, parts=parts)

    def validate(self, split: TrainSplit, val: ValConfig) -> dict[str, float]:
        source = _frozen_bev(self.encoder, split, self.config.model, self.device, cache=False)
        return validate_qa(self.bevlm, source.get, split, val, self.config.seed)


def validate_qa(bevlm: BevLM, bev_of, split: TrainSplit, val: ValConfig, seed: int) -> dict[str, float]:
    """Mean CE per QA category and overall (per sample and category, the token-mean over all its QA of
    that category, packed; averaged over ``val.max_samples`` samples spread over the split),
    and greedy yes/no accuracy on up to ``val.max_yes_no_per_sample`` "Yes."/"No." questions each."""
    ce: dict[str, list[float]] = {c: [] for c in QA_CATEGORIES}
    correct, asked = 0, 0
    items = spread(split.with_qa(QA_CATEGORIES), val.max_samples)
    with eval_mode(bevlm), torch.no_grad():
        for item in items:
            tokens = bevlm.tokens(bev_of([item]))  # (1, N, hidden)
            for category in QA_CATEGORIES:
                pairs = item.qa_in((category,))
                if pairs:  # one packed sequence per category: its token-mean CE
                    loss = bevlm.loss(tokens, [[p.question for p in pairs]], [[p.answer for p in pairs]])
                    ce[category].append(float(loss))
            yes_no = [p for p in item.qa if p.answer.strip().rstrip(".").lower() in ("yes", "no")]
            if yes_no:
                prefix = bevlm.prefill(tokens)
                for pair in yes_no[: val.max_yes_no_per_sample]:
                    reply = bevlm.answer(prefix, pair.question, max_new_tokens=4, capture_attention=False)
                    want = pair.answer.strip().rstrip(".").lower()
                    got = reply.text.strip().lower()
                    correct += int(got.startswith(want))
                    asked += 1
    out: dict[str, float] = {f"qa_ce_{c}": float(np.mean(v)) for c, v in ce.items() if v}
    everything = [x for v in ce.values() for x in v]
    out["qa_ce"] = float(np.mean(everything)) if everything else math.nan
    out["qa_sequences"] = len(everything)
    out["yes_no_accuracy"] = correct / asked if asked else math.nan
    out["yes_no_count"] = asked
    out["qa_samples"] = len(items)
    return out


def random_decoder(llm: LoadedLlm, num_layers: int | None, seed: int) -> LoadedLlm:
    """A randomly initialised causal LM of ``llm``'s architecture (optionally fewer layers) and tokenizer."""
    config = copy.deepcopy(llm.model.config)
    if num_layers is not None:
        config.num_hidden_layers = num_layers
        if getattr(config, "layer_types", None):
            config.layer_types = list(config.layer_types)[:num_layers]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = AutoModelForCausalLM.from_config(config).float()
    layers = config.num_hidden_layers
    return LoadedLlm(
        model=model,
        tokenizer=llm.tokenizer,
        name=f"random-{llm.name}-l{layers}-s{seed}",
        content_hash=state_dict_sha256(model),
    )


class DistillStage(_QAStage):
    """Semantic distillation: the encoder trained with the LLM's CE on ``distill.categories`` plus the
    detection loss. With ``random_aux`` (the ``rand-aux`` stage) a randomly initialised decoder of the
    LLM's architecture is trained in place of the frozen LLM, with a freshly initialised projector."""

    def __init__(
        self, config: TrainConfig, split: TrainSplit, ctx: DistContext, init: CheckpointInfo, random_aux: bool
    ) -> None:
        super().__init__(config, split, ctx)
        self.name = "rand-aux" if random_aux else "distill"
        self.random_aux = random_aux
        self.init = init
        llm = load_llm_for(config.model)
        if random_aux:
            aux = config.rand_aux
            llm = random_decoder(llm, aux.num_layers, aux.init_seed)
        self.llm = llm
        self.encoder = BevEncoder(config.model.encoder)
        self.detection = DetectionHead(config.model.detection)
        self.bevlm = build_bevlm(config.model, llm, with_encoder=False, detection=self.detection)
        loaded: dict[str, nn.Module] = {"encoder": self.encoder, "detection": self.detection}
        projector_modules = dict(self.bevlm.trainable_modules())
        if "projector" in init.modules:
            if random_aux:  # the init's projector targets the real LLM; load it into a throwaway copy
                loaded.update({k: copy.deepcopy(v) for k, v in projector_modules.items()})
            else:
                loaded.update(projector_modules)
        load_checkpoint(init.path, loaded, None if random_aux else llm)
        if random_aux:
            self.bevlm.llm.requires_grad_(True)
        self.encoder.to(self.device)
        self.detection.to(self.device)
        self.bevlm.to(self.device)
        d = config.distill
        self.categories, self.max_qa = d.categories, d.max_qa_per_sample
        self.answer_loss, self.balance_yes_no = d.answer_loss, d.balance_yes_no
        self.existence_only = d.existence_only
        self.sector_knockout = d.sector_knockout
        self.sector_swap, self.donor_bev = 0.0, None  # align only (AlignConfig.sector_swap)
        self.items = self._qa_items(split)
        # A random decoder carries no LLM identity the viewer could check; its projector is not exported.
        self.llm_ref = None if random_aux else self.llm

    def param_groups(self) -> list[ParamGroup]:
        d = self.config.distill
        groups = [
            ParamGroup(
                "encoder",
                _named("encoder", self.encoder) + _named("detection", self.detection),
                d.optim.lr,
                d.optim.weight_decay,
            )
        ]
        projector_lr = self.config.rand_aux.projector_lr if self.random_aux else d.projector_lr
        if projector_lr > 0:
            modules = self.bevlm.trainable_modules()
            params = [p for name in PROJECTOR_MODULES for p in _named(name, modules[name])]
            groups.append(ParamGroup("projector", params, projector_lr, 0.0))
        if self.random_aux:
            groups.append(
                ParamGroup(
                    "decoder",
                    _named("decoder", self.bevlm.llm),
                    self.config.rand_aux.decoder_lr,
                    d.optim.weight_decay,
                )
            )
        return groups

    def state_modules(self) -> dict[str, nn.Module]:
        modules = {"encoder": self.encoder, "detection": self.detection, **self.bevlm.trainable_modules()}
        if self.random_aux:
            modules["decoder"] = self.bevlm.llm
        return modules

    def export_modules(self) -> dict[str, nn.Module]:
        if self.random_aux:
            return {"encoder": self.encoder, "detection": self.detection}
        return {"encoder": self.encoder, "detection": self.detection, **self.bevlm.trainable_modules()}

    def train_mode(self) -> None:
        self.encoder.train()
        self.detection.train()
        self.bevlm.train()
        if self.random_aux:
            self.bevlm.llm.train()

    def loss(self, slots) -> StepLoss:
        d = self.config.distill
        items = self._items(slots)
        bev = encode_items(self.encoder, self.split, items, *_encoding(self.config.model), self.device)
        qa_losses, n_qa, counts = self._qa_loss(self.bevlm, bev, items, slots)
        det_losses = per_sample_detection(
            self.detection(bev), [self.split.sample(i.token).boxes for i in items], self.detection
        )
        qa = torch.stack(qa_losses)
        det = torch.stack([x.total for x in det_losses])
        total = (d.vqa_weight * qa + d.detection_weight * det).sum()
        return StepLoss(
            total=total,
            parts={
                "loss": float(total.detach()),
                "qa_ce": float(qa.detach().sum()),
                "detection": float(det.detach().sum()),
                "qa_per_sample": float(n_qa),
                "knockouts": float(counts["knockouts"]),
            },
        )

    def validate(self, split: TrainSplit, val: ValConfig) -> dict[str, float]:
        out = validate_detection(
            self.encoder,
            self.detection,
            split,
            spread(split.items, val.max_samples),
            self.config.model,
            self.device,
        )
        if not self.random_aux:
            source = _frozen_bev(self.encoder, split, self.config.model, self.device, cache=False)
            out.update(validate_qa(self.bevlm, source.get, split, val, self.config.seed))
        return out


class PlanStage(_StageBase):
    """The planning head on the frozen encoder of ``--init``; the init's other modules ride along."""

    name = "plan"

    def __init__(
        self, config: TrainConfig, split: TrainSplit, ctx: DistContext, init: CheckpointInfo
    ) -> None:
        super().__init__(config, split, ctx)
        self.init = init
        planner_cfg = config.plan.planner
        if planner_cfg.in_channels != config.model.encoder.embed_dim:
            raise ConfigError(
                f"plan.planner.in_channels={planner_cfg.in_channels} must equal model.encoder.embed_dim="
                f"{config.model.encoder.embed_dim}"
            )
        self.encoder = BevEncoder(config.model.encoder)
        self.riders: dict[str, nn.Module] = {"encoder": self.encoder}
        if "detection" in init.modules:
            self.riders["detection"] = DetectionHead(config.model.detection)
        llm = None
        if "projector" in init.modules:
            llm = load_llm_for(config.model)  # to shape the projector and markers, and check its hash
            detection = self.riders.get("detection")
            bevlm = build_bevlm(config.model, llm, with_encoder=False, detection=detection)  # type: ignore[arg-type]
            self.riders.update(bevlm.trainable_modules())
        unknown = set(init.modules) - set(self.riders)
        if unknown:
            raise ConfigError(f"plan: --init {init.path} holds modules {sorted(unknown)} plan cannot carry")
        load_checkpoint(init.path, self.riders, llm)
        self.llm_ref = init.llm
        self.encoder.to(self.device)
        _freeze(self.encoder)
        self.planner = PlannerHead(planner_cfg).to(self.device)
        self.bev = _frozen_bev(self.encoder, split, config.model, self.device, config.plan.cache_bev)
        self.items = [item for item in split.items if item.future_tokens]
        if not self.items:
            raise ConfigError(f"plan: no sample of {split.root} has a following key frame")
        self._targets = {
            item.token: plan_targets(split, item, planner_cfg.num_waypoints, planner_cfg.command_threshold_m)
            for item in self.items
        }

    def param_groups(self) -> list[ParamGroup]:
        optim = self.config.plan.optim
        return [ParamGroup("planner", _named("planner", self.planner), optim.lr, optim.weight_decay)]

    def state_modules(self) -> dict[str, nn.Module]:
        return {"planner": self.planner}

    def export_modules(self) -> dict[str, nn.Module]:
        return {**self.riders, "planner": self.planner}

    def train_mode(self) -> None:
        self.planner.train()

    def _batch(self, items: list[SplitItem], targets: dict[str, PlanTarget]):
        t = [targets[item.token] for item in items]
        return (
            torch.stack([x.waypoints for x in t]).to(self.device),
            torch.stack([x.valid for x in t]).to(self.device),
            torch.tensor([x.command for x in t], device=self.device),
        )

    def loss(self, slots) -> StepLoss:
        items = self._items(slots)
        waypoints, valid, command = self._batch(items, self._targets)
        pred = self.planner(self.bev.get(items), command)  # (B, T, 2)
        losses = [
            planning_loss(pred[i : i + 1], waypoints[i : i + 1], valid[i : i + 1]) for i in range(len(items))
        ]
        total = torch.stack(losses).sum()
        errors = l2_errors(pred.detach(), waypoints)
        l2 = float((errors * valid).sum(1).div(valid.sum(1).clamp(min=1)).sum())
        return StepLoss(total=total, parts={"loss": float(total.detach()), "l2": l2})

    @torch.no_grad()
    def validate(self, split: TrainSplit, val: ValConfig) -> dict[str, float]:
        cfg = self.config.plan.planner
        items = spread([item for item in split.items if item.future_tokens], val.max_samples)
        targets = {
            item.token: plan_targets(split, item, cfg.num_waypoints, cfg.command_threshold_m)
            for item in items
        }
        source = _frozen_bev(self.encoder, split, self.config.model, self.device, cache=False)
        errors, valids = [], []
        with eval_mode(self.planner):
            for item in items:
                waypoints, valid, command = self._batch([item], targets)
                pred = self.planner(source.get([item]), command)
                errors.append(l2_errors(pred, waypoints).cpu().numpy())
                valids.append(valid.cpu().numpy())
        metrics = planning_metrics(np.concatenate(errors), np.concatenate(valids), cfg.dt_s)
        return {**metrics, "plan_samples": len(items)}


Stage = DetectStage | AlignStage | DistillStage | PlanStage

# Modules each stage needs from --init (None: --init optional).
INIT_NEEDS: dict[str, tuple[str, ...] | None] = {
    "detect": None,
    "align": ("encoder", "detection"),
    "distill": ("encoder", "detection", *PROJECTOR_MODULES),
    "rand-aux": ("encoder", "detection"),
    "plan": ("encoder",),
}


def build_stage(
    name: str, config: TrainConfig, split: TrainSplit, ctx: DistContext, init_path: Path | None
) -> Stage:
    if name not in STAGES:
        raise ConfigError(f"unknown stage {name!r}; choose one of {STAGES}")
    if name in ("distill", "rand-aux") and config.model.tokens is not TokenSource.BEV:
        raise ConfigError(
            f"{name} trains the BEV encoder through BEV tokens; model.tokens = "
            f"{config.model.tokens.value!r} is trained by align only"
        )
    needs = INIT_NEEDS[name]
    if init_path is None and needs is not None:
        raise ConfigError(f"{name}: --init DIR is required (an artifact holding {list(needs)})")
    init = (
        read_init(init_path, config, name, needs or ("encoder", "detection"))
        if init_path is not None
        else None
    )
    if name == "detect":
        return DetectStage(config, split, ctx, init)
    assert init is not None
    if name == "align":
        return AlignStage(config, split, ctx, init)
    if name in ("distill", "rand-aux"):
        return DistillStage(config, split, ctx, init, random_aux=name == "rand-aux")
    return PlanStage(config, split, ctx, init)


def stage_settings(name: str, config: TrainConfig):
    """(loop, optim) of a stage; rand-aux runs on the distill settings."""
    section = {
        "detect": config.detect,
        "align": config.align,
        "distill": config.distill,
        "rand-aux": config.distill,
    }.get(name, config.plan)
    return section.loop, section.optim
