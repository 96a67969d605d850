"""Where in the BEV grid did an answer look? Four maps and one number saying how far to trust them.

- :func:`raw_attention`: the captured softmax attention of each answer token over the BEV tokens, for a
  layer range and head set, with attention-sink cells masked.
- :func:`rollout`: attention rollout (Abnar & Zuidema 2020) through all layers over *all* keys (system
  text, question and earlier answer tokens included), then sliced to the BEV tokens.
- :func:`relevancy`: gradient-weighted relevancy (Chefer et al. 2021, "Generic Attention-model
  Explainability"): per layer the head-mean of (dA ⊙ A)^+, accumulated as R <- R + Ā R.
- :func:`faithfulness`: the drop in log p(answer) when the top-k % cells of a map are knocked out,
  against knocking out as many random cells.

Maps are (h, w) on the token grid (row 0 = far front, col 0 = far left), scaled to [0, 1] for display.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from model.lm.bevlm import Answer, BevLM


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class AttributionMap:
    whole: torch.Tensor  # (h, w) float32 in [0, 1]: the whole answer
    # Fraction of the attention (raw, rollout) or relevance (relevancy) that lands on BEV tokens at
    # all, before scaling: a bright map drawn from a 2 % share means little.
    whole_bev_share: float
    per_token: torch.Tensor | None  # (T, h, w) float32 in [0, 1], each token scaled by its own max
    per_token_bev_share: torch.Tensor | None  # (T,)
    masked: torch.Tensor  # (h, w) bool: cells left out of the maps as attention sinks


def _scale(maps: torch.Tensor) -> torch.Tensor:
    """Scale (..., h, w) maps so each one's maximum is 1 (all-zero maps stay zero)."""
    peak = maps.flatten(-2).amax(-1).clamp_min(1e-12)[..., None, None]
    return (maps / peak).float()


# ---------------------------------------------------------------------------------------------
# Raw attention


def sink_cells(attention: torch.Tensor, factor: float = 10.0, fraction: float = 0.5) -> torch.Tensor:
    """Attention-sink BEV cells of an answer's attention (T, layers, heads, h, w) -> (h, w) bool.

    A sink soaks up attention whatever the query: a cell counts as one when it holds more than
    ``factor`` times the uniform share in at least ``fraction`` of all (layer, head) pairs. A cell that
    matters for the answer usually lights up in a few heads, not in most of them. (BOS, the other sink,
    lies outside the BEV slice already.)"""
    T, layers, heads, h, w = attention.shape
    if T == 0:
        return torch.zeros(h, w, dtype=torch.bool)
    per_head = attention.mean(0).reshape(layers * heads, h * w)  # (layers*heads, N)
    share = per_head / per_head.sum(-1, keepdim=True).clamp_min(1e-12)
    hot = share > factor / (h * w)
    return (hot.float().mean(0) >= fraction).reshape(h, w)


def raw_attention(
    answer: Answer,
    layers: range | None = None,
    heads: Sequence[int] | None = None,
    mask_sinks: bool = True,
) -> AttributionMap:
    """Mean captured attention over ``layers`` (default all) and ``heads`` (default all)."""
    if answer.attention is None:
        raise ValueError("this answer was generated without capture_attention")
    att = answer.attention  # (T, L, H, h, w)
    T, L, H, h, w = att.shape
    layers = range(L) if layers is None else layers
    heads = list(range(H)) if heads is None else list(heads)
    if not layers or not heads or max(layers) >= L or min(layers) < 0 or max(heads) >= H or min(heads) < 0:
        raise ValueError(f"layers {layers} / heads {heads} outside the model's {L} layers and {H} heads")
    selected = att[:, list(layers)][:, :, heads].mean(dim=(1, 2))  # (T, h, w)
    bev_share = selected.flatten(1).sum(-1)
    masked = sink_cells(att) if mask_sinks else torch.zeros(h, w, dtype=torch.bool)
    selected = selected.masked_fill(masked, 0.0)
    whole = selected.mean(0) if T else torch.zeros(h, w)
    return AttributionMap(
        whole=_scale(whole),
        whole_bev_share=float(bev_share.mean()) if T else 0.0,
        per_token=_scale(selected),
        per_token_bev_share=bev_share,
        masked=masked,
    )


# ---------------------------------------------------------------------------------------------
# Rollout and relevancy


def rollout_rows(
    attentions: Sequence[torch.Tensor], query_positions: torch.Tensor, residual: float = 0.5
) -> torch.Tensor:
    """Rows ``query_positions`` of the attention rollout  Ã_L · ... · Ã_1,  Ã_l = (1 - r) A_l + r I.

    ``attentions``: per layer (L, L) head-averaged attention, bottom layer first; -> (Q, L).
    Propagating row vectors from the top layer down costs Q·L² per layer instead of L³ for the product."""
    n = attentions[0].shape[-1]
    rows = torch.zeros(len(query_positions), n, dtype=torch.float32, device=attentions[0].device)
    rows[torch.arange(len(query_positions)), query_positions] = 1.0
    for A in reversed(attentions):
        rows = (1.0 - residual) * (rows @ A.float()) + residual * rows
    return rows


def relevancy_rows(weighted: Sequence[torch.Tensor], query_positions: torch.Tensor) -> torch.Tensor:
    """Rows of Chefer's R = (I + Ā_L) ... (I + Ā_1) for per-layer (L, L) maps Ā_l, bottom first; -> (Q, L)."""
    n = weighted[0].shape[-1]
    rows = torch.zeros(len(query_positions), n, dtype=torch.float32, device=weighted[0].device)
    rows[torch.arange(len(query_positions)), query_positions] = 1.0
    for A in reversed(weighted):
        rows = rows + rows @ A.float()
    return rows


def _bev_maps(rows: torch.Tensor, model: BevLM) -> tuple[torch.Tensor, torch.Tensor]:
    """(T, L) rows over the sequence -> (T, h, w) BEV maps and (T,) BEV share of each row."""
    h, w = model.token_grid
    bev = rows[:, model.bev_slice].clamp_min(0.0)
    share = bev.sum(-1) / rows.clamp_min(0.0).sum(-1).clamp_min(1e-12)
    return bev.reshape(-1, h, w).cpu(), share.cpu()


def rollout(model: BevLM, bev_tokens: torch.Tensor, question: str, answer: Answer) -> AttributionMap:
    """Attention rollout for each answer token; the whole-answer map is the mean of the token maps."""
    with torch.no_grad():
        scored = model.score_answer(bev_tokens, question, answer.token_ids, output_attentions=True)
        attentions = [a[0].float().mean(0) for a in scored.attentions]  # per layer (L, L), head mean
        rows = rollout_rows(attentions, scored.query_positions)
    maps, share = _bev_maps(rows, model)
    h, w = model.token_grid
    return AttributionMap(
        whole=_scale(maps.mean(0)),
        whole_bev_share=float(share.mean()),
        per_token=_scale(maps),
        per_token_bev_share=share,
        masked=torch.zeros(h, w, dtype=torch.bool),
    )


def relevancy(
    model: BevLM, bev_tokens: torch.Tensor, question: str, answer: Answer, per_token: bool = False
) -> AttributionMap:
    """Gradient-weighted relevancy. The target is log p of the whole answer (one backward pass) and,
    with ``per_token``, of each token (one more pass per token). Chefer et al. use the class logit; log p
    is the quantity :func:`faithfulness` tests. Memory grows with layers * heads * L^2."""
    bev_tokens = bev_tokens.detach().clone().requires_grad_(True)  # gives the frozen LLM a graph
    with torch.enable_grad():
        scored = model.score_answer(bev_tokens, question, answer.token_ids, output_attentions=True)
        attentions, queries = scored.attentions, scored.query_positions
        targets = [scored.logprobs[0].sum()] + (list(scored.logprobs[0]) if per_token else [])
        rows = []  # (1, L) for the whole answer, then one (1, L) per token
        for i, target in enumerate(targets):
            grads = torch.autograd.grad(target, attentions, retain_graph=i < len(targets) - 1)
            weighted = [
                (g[0] * a[0]).clamp_min(0.0).mean(0).detach() for g, a in zip(grads, attentions, strict=True)
            ]
            # The whole answer is predicted from every answer query, a token from its own query only.
            own = queries if i == 0 else queries[i - 1 : i]
            rows.append(relevancy_rows(weighted, own).sum(0, keepdim=True))
    maps, share = _bev_maps(torch.cat(rows), model)  # (1 + T', h, w), (1 + T',)
    h, w = model.token_grid
    return AttributionMap(
        whole=_scale(maps[0]),
        whole_bev_share=float(share[0]),
        per_token=_scale(maps[1:]) if per_token else None,
        per_token_bev_share=share[1:] if per_token else None,
        masked=torch.zeros(h, w, dtype=torch.bool),
    )


# ---------------------------------------------------------------------------------------------
# Faithfulness


class Knockout(enum.Enum):
    # The mean of the sample's own BEV tokens: keeps the replaced inputs at the scale the LLM sees,
    # so the drop measures lost information, not an out-of-distribution shock (what zeros give).
    MEAN = "mean"
    ZERO = "zero"


@dataclass(frozen=True)
class Faithfulness:
    score: float  # top_drop - mean(random_drops); > 0: the map points at cells the answer depends on
    top_drop: float  # log p(answer) - log p(answer | top-k cells of the map knocked out)
    random_drops: tuple[float, ...]  # the same for k random cells, one per draw
    base_logprob: float
    num_knocked_out: int
    knockout: Knockout


def faithfulness(
    model: BevLM,
    bev_tokens: torch.Tensor,
    question: str,
    answer_ids: Sequence[int],
    bev_map: torch.Tensor,
    top_percent: float = 10.0,
    random_draws: int = 4,
    seed: int = 0,
    knockout: Knockout = Knockout.MEAN,
) -> Faithfulness:
    """Knock out the top ``top_percent`` % cells of ``bev_map`` (h, w) in ``bev_tokens`` (1, N, hidden)
    and compare the drop in log p(answer) with ``random_draws`` seeded random knock-outs of as many
    cells. All variants run as one batch of teacher-forced forwards."""
    N = model.num_bev_tokens
    if tuple(bev_map.shape) != model.token_grid:
        raise ValueError(f"map {tuple(bev_map.shape)} is not on the token grid {model.token_grid}")
    if not 0 < top_percent <= 100 or random_draws < 1:
        raise ValueError(
            f"top_percent must be in (0, 100] and random_draws >= 1, got {top_percent}, {random_draws}"
        )
    k = max(1, round(N * top_percent / 100))
    top = torch.argsort(bev_map.flatten().float(), descending=True, stable=True)[:k]
    generator = torch.Generator().manual_seed(seed)
    draws = [torch.randperm(N, generator=generator)[:k] for _ in range(random_draws)]

    tokens = bev_tokens.detach()[0]  # (N, hidden)
    fill = tokens.mean(0) if knockout is Knockout.MEAN else torch.zeros_like(tokens[0])
    variants = [tokens]
    for cells in [top, *draws]:
        knocked = tokens.clone()
        knocked[cells.to(tokens.device)] = fill
        variants.append(knocked)
    with torch.no_grad():
        logp = model.score_answer(torch.stack(variants), question, answer_ids).logprobs.sum(
            -1
        )  # (2 + draws,)
    base, top_lp, random_lp = float(logp[0]), float(logp[1]), [float(x) for x in logp[2:]]
    random_drops = tuple(base - x for x in random_lp)
    top_drop = base - top_lp
    return Faithfulness(
        score=top_drop - sum(random_drops) / len(random_drops),
        top_drop=top_drop,
        random_drops=random_drops,
        base_logprob=base,
        num_knocked_out=k,
        knockout=knockout,
    )
