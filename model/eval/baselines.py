"""The paper's three existence baselines (appendix, "Baselines Details").

- **Majority class**: per detection class, the more frequent answer among the training split's existence
  questions about it (status and view ignored); ties go to "No", a class without training questions
  takes the majority over all of them.
- **Region-masked linear probe**: the BEV features masked to the question's view sector (from the
  calibration, ``ViewSectors.sector_mask``), global max pool, LayerNorm, then a linear classifier of the
  question's class. The mask and pool have no parameters, so they run once per (sample, view)
  (``pool_view_features``) and the probe trains on the pooled vectors with fixed epochs and learning
  rate, seeded.
- **Detection rule**: "yes" when a decoded box has the question's class, lies in its view sector and
  within ±51.2 m, and has the asked moving status (speed > 0.2 m/s for "moving"; at most that for parked,
  stopped, standing, sitting). A box carries no rider attribute, so rider statuses check class and view.
  The score threshold is chosen on the training split (``fit_detection_threshold``), never on val.
- **Occupancy readout** (ours, beside the paper's three): the detection head's dense occupancy branch
  read where the question asks. Per question one number, the highest probability of the asked class in
  the asked view sector (for "moving", of the class and the moving channel both), and a logistic
  regression on it with a weight and a bias per class and per status, fitted on the training split.
  The class terms alone are the majority prior; the rest is what the BEV adds to it. It reads the
  branch that is trained on exactly what an existence question asks, where the box decoder has to
  get centre, size and score right and the probe has one max-pooled feature vector per sector.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain

import numpy as np
import torch
from torch import Tensor, nn

from model.bev.detection import OCCUPANCY_CHANNELS, DetectedBox
from model.data.existence_query import VIEWS, ExistenceQuery
from model.data.geometry import MOVING_SPEED_MPS, BevGrid, ViewSectors, in_bev_range
from model.data.sample import DETECTION_CLASSES
from model.data.world.questions import QUESTION_STATUSES

# ---------------------------------------------------------------------------------------------
# Majority class


@dataclass(frozen=True)
class MajorityClass:
    answers: dict[str, bool]  # class -> majority answer among its training questions
    fallback: bool  # majority over all training questions, for classes without any
    counts: dict[str, tuple[int, int]]  # class -> (yes, no) training counts

    @staticmethod
    def fit(classes: Sequence[str], answers: Sequence[bool]) -> MajorityClass:
        if len(classes) != len(answers):
            raise ValueError(f"{len(classes)} classes for {len(answers)} answers")
        if not classes:
            raise ValueError("the majority-class baseline needs training questions")
        yes = Counter(c for c, a in zip(classes, answers, strict=True) if a)
        no = Counter(c for c, a in zip(classes, answers, strict=True) if not a)
        counts = {c: (yes[c], no[c]) for c in DETECTION_CLASSES if yes[c] + no[c]}
        return MajorityClass(
            answers={c: y > n for c, (y, n) in counts.items()},
            fallback=sum(yes.values()) > sum(no.values()),
            counts=counts,
        )

    def predict(self, cls: str) -> bool:
        return self.answers.get(cls, self.fallback)


# ---------------------------------------------------------------------------------------------
# Region-masked linear probe


def view_masks(sectors: ViewSectors, grid: BevGrid) -> np.ndarray:
    """(6, rows, cols) bool sector masks in ``VIEWS`` order."""
    masks = np.stack([sectors.sector_mask(grid, view) for view in VIEWS])
    empty = [view for view, m in zip(VIEWS, masks, strict=True) if not m.any()]
    if empty:
        raise ValueError(f"views {empty} cover no cell of a {grid.rows}x{grid.cols} grid")
    return masks


def masked_max_pool(bev: Tensor, masks: Tensor) -> Tensor:
    """bev (B, C, H, W), masks (V, H, W) bool -> (B, V, C): per view, the max over its cells."""
    if bev.shape[-2:] != masks.shape[-2:]:
        raise ValueError(f"BEV grid {tuple(bev.shape[-2:])} and mask grid {tuple(masks.shape[-2:])} differ")
    fill = torch.finfo(bev.dtype).min
    masked = bev[:, None].masked_fill(~masks[None, :, None], fill)  # (B, V, C, H, W)
    return masked.flatten(-2).amax(dim=-1)


def sector_masks(sectors: ViewSectors, grid: BevGrid, bev: Tensor) -> Tensor:
    """(6, H, W) bool view masks for ``bev`` (..., H, W), a map on ``grid``'s extent at its own resolution."""
    grid = grid.with_cells(bev.shape[-2], bev.shape[-1])
    return torch.from_numpy(view_masks(sectors, grid)).to(bev.device)


def pool_view_features(bev: Tensor, sectors: ViewSectors, grid: BevGrid) -> Tensor:
    """BEV features (B, C, H, W) on ``grid``'s resolution -> (B, 6, C) region features in VIEWS order."""
    return masked_max_pool(bev, sector_masks(sectors, grid, bev))


class RegionProbe(nn.Module):
    """LayerNorm on a pooled region feature, then one linear existence classifier per class."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.weight = nn.Parameter(torch.zeros(len(DETECTION_CLASSES), channels))
        self.bias = nn.Parameter(torch.zeros(len(DETECTION_CLASSES)))
        nn.init.normal_(self.weight, std=channels**-0.5)

    def forward(self, pooled: Tensor, class_index: Tensor) -> Tensor:
        """pooled (N, C), class_index (N,) -> (N,) existence logits."""
        x = self.norm(pooled)
        return (x * self.weight[class_index]).sum(-1) + self.bias[class_index]


@dataclass(frozen=True)
class ProbeConfig:
    epochs: int = 50
    lr: float = 1e-2
    weight_decay: float = 1e-4
    batch_size: int = 256
    seed: int = 0


def class_indices(classes: Sequence[str]) -> Tensor:
    return torch.tensor([DETECTION_CLASSES.index(c) for c in classes], dtype=torch.long)


def train_region_probe(
    pooled: Tensor, classes: Sequence[str], labels: Sequence[bool], config: ProbeConfig = ProbeConfig()
) -> RegionProbe:
    """Fit on (N, C) pooled features of the questions' (sample, view), their classes and answers.

    AdamW on the binary cross-entropy for a fixed number of epochs; the initialisation and the batch
    order come from ``config.seed`` alone, so the same inputs give the same probe."""
    if not len(pooled) == len(classes) == len(labels) or not len(labels):
        raise ValueError(
            f"need matching, non-empty inputs: {len(pooled)} features, {len(classes)}, {len(labels)}"
        )
    generator = torch.Generator().manual_seed(config.seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        probe = RegionProbe(pooled.shape[1])
    x = pooled.detach().float()
    cls = class_indices(classes)
    y = torch.tensor(labels, dtype=torch.float32)
    optimizer = torch.optim.AdamW(probe.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    loss_fn = nn.BCEWithLogitsLoss()
    for _ in range(config.epochs):
        order = torch.randperm(len(y), generator=generator)
        for start in range(0, len(y), config.batch_size):
            batch = order[start : start + config.batch_size]
            optimizer.zero_grad()
            loss_fn(probe(x[batch], cls[batch]), y[batch]).backward()
            optimizer.step()
    return probe.eval()


@torch.no_grad()
def probe_predict(probe: RegionProbe, pooled: Tensor, classes: Sequence[str]) -> list[bool]:
    return (probe(pooled.float(), class_indices(classes)) > 0).tolist()


def question_features(view_features: Tensor, views: Sequence[str]) -> Tensor:
    """view_features (N, 6, C) of each question's sample, views (N,) -> (N, C) the asked view's row."""
    index = torch.tensor([VIEWS.index(v) for v in views], dtype=torch.long)
    return view_features[torch.arange(len(index)), index]


# ---------------------------------------------------------------------------------------------
# Detection rule

_STILL_STATUSES = frozenset({"parked", "stopped", "standing", "sitting"})


def box_answers(query: ExistenceQuery, box: DetectedBox, sectors: ViewSectors) -> bool:
    """Does one decoded box satisfy the question's class, view, range and moving status?"""
    x, y = float(box.center_ego[0]), float(box.center_ego[1])
    if (
        box.detection_class != query.cls
        or not in_bev_range(x, y)
        or sectors.view_of_point(x, y) != query.view
    ):
        return False
    speed = float(np.hypot(box.velocity[0], box.velocity[1]))
    if query.status == "moving":
        return speed > MOVING_SPEED_MPS
    if query.status in _STILL_STATUSES:
        return speed <= MOVING_SPEED_MPS
    return True  # "" (any status) and rider statuses, which a box cannot tell


def detection_rule(
    query: ExistenceQuery, boxes: Sequence[DetectedBox], sectors: ViewSectors, min_score: float
) -> bool:
    """ "Yes" when some box with score >= ``min_score`` answers the question."""
    return any(box.score >= min_score and box_answers(query, box, sectors) for box in boxes)


def fit_detection_threshold(
    queries: Sequence[ExistenceQuery],
    answers: Sequence[bool],
    boxes: Sequence[Sequence[DetectedBox]],
    sectors: Sequence[ViewSectors],
    candidates: Sequence[float] = tuple(np.round(np.arange(0.1, 0.91, 0.05), 2)),
) -> float:
    """The candidate score threshold with the best training accuracy (the lowest one on ties)."""
    if not len(queries) == len(answers) == len(boxes) == len(sectors) or not queries:
        raise ValueError("need matching, non-empty training queries, answers, boxes and sectors")

    def accuracy(threshold: float) -> float:
        hits = [
            detection_rule(q, b, s, threshold) == a
            for q, a, b, s in zip(queries, answers, boxes, sectors, strict=True)
        ]
        return sum(hits) / len(hits)

    scores = [accuracy(float(t)) for t in candidates]
    return float(candidates[int(np.argmax(scores))])


# ---------------------------------------------------------------------------------------------
# Occupancy readout

# Every status word a question may carry ("" = any status; "sitting" as existence_query.py allows it).
STATUSES: tuple[str, ...] = tuple(sorted({"", "sitting", *chain.from_iterable(QUESTION_STATUSES.values())}))
_MOVING = OCCUPANCY_CHANNELS.index("moving")


def pool_view_occupancy(occupancy: Tensor, masks: Tensor) -> Tensor:
    """occupancy (B, 11, H, W) probabilities in OCCUPANCY_CHANNELS order, masks (6, H, W) bool view
    sectors -> (B, 6, 2, 10): per view and class, the highest probability of the class in the sector
    ([..., 0, :]) and of the class and the moving channel both, min(class, moving) ([..., 1, :])."""
    classes = occupancy[:, : len(DETECTION_CLASSES)]  # (B, 10, H, W)
    moving = torch.minimum(classes, occupancy[:, _MOVING : _MOVING + 1])  # (B, 10, H, W)
    return torch.stack([masked_max_pool(classes, masks), masked_max_pool(moving, masks)], dim=2)


def occupancy_score(query: ExistenceQuery, view_occupancy: Tensor) -> float:
    """The number the readout reads for ``query``, from its sample's ``pool_view_occupancy`` (6, 2, 10)."""
    which = 1 if query.status == "moving" else 0
    return float(view_occupancy[VIEWS.index(query.view), which, DETECTION_CLASSES.index(query.cls)])


def _readout_features(queries: Sequence[ExistenceQuery], scores: Sequence[float]) -> Tensor:
    """(N, 2 * (classes + statuses)): one-hot class and status, and each times the score's logit."""
    p = np.clip(np.asarray(scores, dtype=np.float64), 1e-4, 1 - 1e-4)
    logit = torch.tensor(np.log(p / (1 - p)), dtype=torch.float32)[:, None]  # (N, 1)
    onehot = torch.zeros(len(queries), len(DETECTION_CLASSES) + len(STATUSES))
    for i, q in enumerate(queries):
        onehot[i, DETECTION_CLASSES.index(q.cls)] = 1.0
        onehot[i, len(DETECTION_CLASSES) + STATUSES.index(q.status)] = 1.0
    return torch.cat([onehot, onehot * logit], dim=1)


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class OccupancyReadout:
    weight: Tensor  # (2 * (classes + statuses),)
    bias: Tensor  # ()

    @staticmethod
    def fit(
        queries: Sequence[ExistenceQuery], scores: Sequence[float], answers: Sequence[bool], l2: float = 1e-3
    ) -> OccupancyReadout:
        """Logistic regression (L-BFGS to convergence from zeros, a small L2 term: deterministic)."""
        if not len(queries) == len(scores) == len(answers) or not queries:
            raise ValueError("need matching, non-empty training queries, scores and answers")
        x = _readout_features(queries, scores)
        y = torch.tensor(answers, dtype=torch.float32)
        weight = torch.zeros(x.shape[1], requires_grad=True)
        bias = torch.zeros((), requires_grad=True)
        optimizer = torch.optim.LBFGS([weight, bias], max_iter=500, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            optimizer.zero_grad()
            loss = nn.functional.binary_cross_entropy_with_logits(x @ weight + bias, y)
            loss = loss + l2 * weight.square().sum()
            loss.backward()
            return loss

        optimizer.step(closure)
        return OccupancyReadout(weight.detach(), bias.detach())

    @torch.no_grad()
    def predict(self, queries: Sequence[ExistenceQuery], scores: Sequence[float]) -> list[bool]:
        if not queries:
            return []
        return ((_readout_features(queries, scores) @ self.weight + self.bias) > 0).tolist()
