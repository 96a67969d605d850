"""Where in the BEV grid did an answer look? Four maps and one number saying how far to trust them.

- :func:`raw_attention`: the captured softmax attention of each answer token over the BEV tokens, for a
  layer range and head set, with attention-sink cells masked.
- :func:`rollout`: attention rollout (Abnar & Zuidema 2020) through all layers over *all* keys (system
  text, question and earlier answer tokens included), then sliced to the BEV tokens.
- :func:`relevancy`: gradient-weighted relevancy (Chefer et al. 2021, "Generic Attention-model
  Explainability"): per layer the head-mean of (dA ⊙ A)^+, accumulated as R <- R + Ā R.
- :func:`token_activation_map`: Token Activation Map (Li et al., ICCV 2025): each BEV token's last
  hidden state read through the LM head for the answer token, minus the interference that the earlier
  context tokens' own maps explain (estimated causal inference), then a rank Gaussian filter. No
  gradients, and no attention: the attention sink that puts raw attention's peak on the first token
  does not enter it.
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
    bev = rows[:, model.bev_positions].clamp_min(0.0)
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
# Token activation map


def rank_gaussian_filter(heat: torch.Tensor, kernel: int = 3) -> torch.Tensor:
    """TAM's denoising filter on (h, w) >= 0: each cell becomes a Gaussian-weighted mean of its sorted
    ``kernel`` x ``kernel`` window, centred on the window's median rank, with a width equal to the
    window's coefficient of variation. A lone spike (noise) sits at the top rank and gets little
    weight; a coherent blob keeps its level. Windows whose mean is 0 stay 0."""
    if kernel % 2 != 1:
        raise ValueError(f"kernel must be odd, got {kernel}")
    h, w = heat.shape
    pad = kernel // 2
    # reflect needs a side longer than the pad; replicate covers the 1-cell maps of tiny models
    mode = "reflect" if min(h, w) > pad else "replicate"
    padded = torch.nn.functional.pad(heat.float()[None, None], (pad, pad, pad, pad), mode=mode)
    windows = torch.nn.functional.unfold(padded, kernel).transpose(1, 2)[0]  # (h*w, k*k)
    ranked = windows.sort(dim=-1).values
    mean = ranked.mean(-1, keepdim=True)  # (h*w, 1)
    sigma = (ranked.std(-1, unbiased=False, keepdim=True) / mean.clamp_min(1e-12)).clamp_min(1e-6)
    offset = torch.arange(kernel * kernel, dtype=torch.float32) - (kernel * kernel) // 2  # (k*k,)
    weights = torch.exp(-(offset**2) / (2 * sigma**2))
    weights = weights / weights.sum(-1, keepdim=True)
    value = (ranked * weights).sum(-1)
    return torch.where(mean[:, 0] > 0, value, torch.zeros_like(value)).reshape(h, w)


def _remove_interference(target: torch.Tensor, context: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """TAM's estimated causal inference: ``target`` (N,) minus the least-squares multiple of the
    context maps' (J, N) mean weighted by ``weights`` (J,) >= 0, clipped at 0."""
    if len(context) == 0 or float(weights.sum()) <= 0:
        return target
    interference = (context * (weights / weights.sum())[:, None]).sum(0)  # (N,)
    denom = float((interference * interference).sum())
    scale = float((target * interference).sum()) / denom if denom > 0 else 0.0
    return (target - scale * interference).clamp_min(0.0)


def token_activation_map(
    model: BevLM, bev_tokens: torch.Tensor, question: str, answer: Answer
) -> AttributionMap:
    """TAM for each answer token; the whole-answer map is the mean of the (filtered) token maps.

    For answer token t with id y_t: A_t[i] = max(0, logit of y_t read from BEV token i's last hidden
    state). Its context is the question's words and the earlier answer tokens j < t (those with an id
    other than y_t): each has its own map A_j (for its own id), weighted by how strongly its position
    activates y_t. ``_remove_interference`` subtracts what that weighted context explains, and
    ``rank_gaussian_filter`` removes isolated spikes. ``whole_bev_share``: the BEV tokens' share of the
    positive y_t activation over the BEV tokens and the context."""
    if not answer.token_ids:
        raise ValueError("no answer tokens to explain")
    h, w = model.token_grid
    with torch.no_grad():
        scored = model.score_answer(bev_tokens, question, answer.token_ids, output_hidden=True)
        hidden = scored.hidden[0].float()  # (L, hidden)
        head = model.llm.get_output_embeddings().weight.float()  # (V, hidden)
        ids = list(scored.sequence_ids)
        first = int(scored.query_positions[0]) + 1  # sequence index of the first answer token
        q_span = scored.question_slice or slice(0, 0)
        context_pos = list(range(q_span.start, q_span.stop))
        context_pos += list(range(first, first + len(answer.token_ids)))  # answer tokens, in order
        context_ids = [ids[p] for p in context_pos]
        classes = torch.tensor(sorted(set(context_ids) | set(answer.token_ids)))
        column = {int(c): k for k, c in enumerate(classes)}
        logits = (hidden @ head[classes].T).clamp_min(0.0)  # (L, K): positive class activations
        bev_maps = logits[scored.bev_positions]  # (N, K)
        n_question = len(context_pos) - len(answer.token_ids)
        maps, shares = [], []
        for t, y in enumerate(answer.token_ids):
            own = bev_maps[:, column[y]]  # (N,)
            earlier = [j for j in range(n_question + t) if context_ids[j] != y]
            ctx_maps = (
                torch.stack([bev_maps[:, column[context_ids[j]]] for j in earlier]) if earlier else own[:0]
            )
            ctx_weights = logits[[context_pos[j] for j in earlier], column[y]] if earlier else own[:0]
            cleaned = _remove_interference(own, ctx_maps.reshape(-1, own.shape[0]), ctx_weights)
            maps.append(rank_gaussian_filter(cleaned.reshape(h, w)))
            total = float(own.sum() + ctx_weights.sum())
            shares.append(float(own.sum()) / total if total > 0 else 0.0)
    per_token = _scale(torch.stack(maps))  # (T, h, w)
    return AttributionMap(
        whole=_scale(per_token.mean(0)),
        whole_bev_share=float(sum(shares) / len(shares)),
        per_token=per_token,
        per_token_bev_share=torch.tensor(shares),
        masked=torch.zeros(h, w, dtype=torch.bool),
    )


class MapMethod(enum.Enum):
    """The four where-it-looked maps."""

    MEAN = "mean"  # captured attention, mean over a layer range and all heads, sinks masked
    ROLLOUT = "rollout"  # attention rollout through all layers
    RELEVANCY = "relevancy"  # gradient-weighted relevancy (Chefer et al.)
    TAM = "tam"  # token activation map (Li et al.)


def answer_map(
    method: MapMethod, model: BevLM, bev_tokens: torch.Tensor, question: str, answer: Answer
) -> AttributionMap:
    """``method``'s map of ``answer`` at its defaults (mean attention: all layers; ``answer`` must have
    been generated with ``capture_attention``)."""
    if method is MapMethod.MEAN:
        return raw_attention(answer)
    if method is MapMethod.ROLLOUT:
        return rollout(model, bev_tokens, question, answer)
    if method is MapMethod.RELEVANCY:
        return relevancy(model, bev_tokens, question, answer)
    return token_activation_map(model, bev_tokens, question, answer)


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


# ---------------------------------------------------------------------------------------------
# Memory, estimated from the model's sizes before anything runs (the viewer refuses a request over its cap)


@dataclass(frozen=True)
class LlmSizes:
    layers: int
    heads: int
    hidden: int
    intermediate: int  # the MLP's width
    element_bytes: int  # of the LLM's activations (attention weights are float32 whatever the dtype)

    @classmethod
    def of(cls, model: BevLM) -> LlmSizes:
        text = model.llm.config.get_text_config()
        return cls(
            layers=int(text.num_hidden_layers),
            heads=int(text.num_attention_heads),
            hidden=int(text.hidden_size),
            intermediate=int(getattr(text, "intermediate_size", 4 * text.hidden_size)),
            element_bytes=next(model.llm.parameters()).element_size(),
        )


def scored_length(model: BevLM, question: str, answer_tokens: int) -> int:
    """Tokens of the teacher-forced sequence that rollout, relevancy and faithfulness run: prompt, BEV
    tokens, question, answer."""
    return len(model.prefix_ids) + len(model.question_ids(question)) + answer_tokens


def rollout_bytes(sizes: LlmSizes, length: int) -> int:
    """:func:`rollout`: every layer's (heads, L, L) float32 attention is kept for the product, plus the
    layer being computed (scores, masked scores, softmax, activations). Measured on SmolLM2 at 688
    tokens: 549 MB, against 553 MB here."""
    square = sizes.heads * length * length * 4
    layer = length * (3 * sizes.intermediate + 4 * sizes.hidden) * sizes.element_bytes
    return sizes.layers * square + 3 * square + layer


def relevancy_bytes(sizes: LlmSizes, length: int) -> int:
    """:func:`relevancy`: every layer's attention twice (kept for the backward pass, and its gradient),
    each layer's head-mean product, the activations autograd keeps for the input gradient (three
    MLP-wide and four hidden-wide tensors per layer) and the layer being computed. Per-token passes
    reuse the one graph: no higher peak. Measured on SmolLM2 at 688 tokens: 1,570 MB, against 1,620 MB
    here."""
    square = sizes.heads * length * length * 4
    head_means = sizes.layers * length * length * 4
    activations = sizes.layers * length * (3 * sizes.intermediate + 4 * sizes.hidden) * sizes.element_bytes
    return 2 * sizes.layers * square + head_means + activations + 3 * square


def faithfulness_bytes(sizes: LlmSizes, length: int, random_draws: int = 4) -> int:
    """:func:`faithfulness`: one batch of 2 + ``random_draws`` forwards without gradients; per layer the
    batch's attention scores (when the kernel materialises them) and its activations."""
    batch = 2 + random_draws
    scores = 2 * batch * sizes.heads * length * length * 4
    activations = batch * length * (3 * sizes.intermediate + 4 * sizes.hidden) * sizes.element_bytes
    return scores + activations


def tam_bytes(sizes: LlmSizes, length: int) -> int:
    """:func:`token_activation_map`: one forward without gradients (one layer's attention scores when
    the kernel materialises them, its activations) and the last hidden state it keeps in float32."""
    scores = 2 * sizes.heads * length * length * 4
    activations = length * (3 * sizes.intermediate + 4 * sizes.hidden) * sizes.element_bytes
    return scores + activations + length * sizes.hidden * 4
