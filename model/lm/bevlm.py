"""BevLM: BEV encoder -> token downsampler -> MLP projector -> frozen LLM, the API that training,
evaluation and the viewer share.

Prompt (ChatML shown; any chat template works, and a plain format is used without one)::

    <|im_start|>system\n{system}<|im_end|>\n<|im_start|>user\n<bev><BEV_CONTEXT>...x N...</bev>   <- prefix
    \n{question}<|im_end|>\n<|im_start|>assistant\n                                                <- question
    {answer}<|im_end|>                                                                             <- answer

With ``bev_layout=BevLayout.VIEWS`` the block holds the same N placeholders grouped by view sector, each
group after its view's name: ``<bev>front:<BEV_CONTEXT>...\nfront right:<BEV_CONTEXT>...</bev>``.

The BEV block comes first so that everything up to and including ``</bev>`` (system prompt, user
header, BEV tokens) is the same for every question on a sample: :meth:`BevLM.prefill` runs it once
into a KV cache (:class:`BevPrefix`) that :meth:`BevLM.answer` reuses for each question.

``<BEV_CONTEXT>`` placeholder embeddings are replaced by the projected BEV tokens with a mask and
``masked_scatter`` (the Hugging Face LLaVA way), taken in the prompt's order of the cells, so the BEV
positions in the sequence are simply where the placeholder ids are; ``BevLM.bev_positions`` maps each
token-grid cell to its place, and every map and captured attention row comes back in grid order.
The learned ``<bev>``/``</bev>`` rows live in :class:`BevMarkers`, a small module of their own: the
LLM's embedding table stays frozen and unmodified (the ids of the added tokens may even lie beyond
it), so one loaded LLM can be shared by several BevLMs.

With ``tokens=TokenSource.IMAGE`` the same prompt carries the paper's image tokens instead (I_UniAD: the
encoder's own six-camera features before BEV fusion, ``model.bev.image_tokens``), wrapped in the same
``<bev> ... </bev>`` markers as the paper wraps both kinds; ``encode`` and ``tokens`` keep their roles,
so callers work unchanged for either source.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tokenizers import AddedToken
from torch import nn
from transformers import AttentionInterface, DynamicCache
from transformers.cache_utils import Cache, DynamicLayer
from transformers.integrations.sdpa_attention import repeat_kv, sdpa_attention_forward
from transformers.masking_utils import AttentionMaskInterface, sdpa_mask

from model.bev.detection import OCCUPANCY_CHANNELS, DetectionHead
from model.bev.image_tokens import ImageTokenConfig, ImageTokenizer
from model.data.geometry import BevGrid
from model.data.sample import CAMERA_NAMES
from model.lm.llm import LoadedLlm
from model.lm.packed import at_most_threads
from model.lm.projector import (
    BevLayout,
    MlpProjector,
    ProjectorConfig,
    TokenDownsampler,
    TokenSource,
    grid_to_tokens,
    view_groups,
)

BEV_OPEN = "<bev>"
BEV_CLOSE = "</bev>"
BEV_CONTEXT = "<BEV_CONTEXT>"
SYSTEM_PROMPT = "You are a driving assistant. Answer questions about the scene around the ego car."
# Strings that only locate the question/answer inside the rendered chat template.
_QUESTION_SENTINEL = "\x00QUESTION\x00"
_ANSWER_SENTINEL = "\x00ANSWER\x00"
IGNORE_INDEX = -100  # label value of every token that is not part of an answer (HF convention)
# Tokens the C kernel's step takes in one call in an answer (the question after a cached prefix); more
# go to the fp32 matmuls. At 625 BEV tokens, one thread of the step against two of the fp32 path (beside
# a training run): 13 tokens 83 against 150 ms, 32 tokens 177 against 206, 64 tokens 382 against 352.
FUSED_MAX_TOKENS = 32


class AnswerLoss(enum.Enum):
    """How the answer cross-entropy of packed QA is averaged."""

    # Over every answer token: a one-word "Yes." weighs as little as its two tokens, so in a sample
    # whose other answers are sentences the yes/no decision is a few per cent of the signal.
    PER_TOKEN = "per_token"
    # Per QA first, then over the QA: every question counts the same, however long its answer.
    PER_QA = "per_qa"


# ---------------------------------------------------------------------------------------------
# Attention. One implementation serves every call, so nothing is switched on the shared LLM between
# calls (two BevLMs on one LLM, worker threads): sdpa by default; with a ``bev_capture`` kwarg it also
# computes the softmax row of the last query, only for the keys asked for (the BEV positions); with
# ``output_attentions`` it runs eager attention and returns the full weights. HF's AttentionInterface
# is the documented hook for this, and the mask is sdpa's (None for plain causal, else bool or float).

BEVLM_ATTENTION = "bevlm_sdpa_capture"


class AttentionCapture:
    """Collects, per layer, the last query's attention over ``keys``: (B, heads, len(keys))."""

    def __init__(self, num_layers: int, keys: torch.Tensor | slice):  # keys: (K,) sequence indices
        self.keys = keys
        self.rows: list[torch.Tensor | None] = [None] * num_layers

    def stacked(self) -> torch.Tensor:  # (B, layers, heads, K)
        if any(r is None for r in self.rows):
            raise RuntimeError("attention was not captured for every layer")
        return torch.stack(self.rows, dim=1)  # type: ignore[arg-type]


def _attention_weights(module, query: torch.Tensor, key: torch.Tensor, mask, scale: float) -> torch.Tensor:
    """Softmax attention (B, heads, q, K) in float32 of the last q queries over all K keys."""
    B, H, q, d = query.shape
    kv_heads, K = key.shape[1], key.shape[2]
    # Query heads grouped by the key head they share (GQA), so the keys are never copied per head.
    grouped = query.reshape(B, kv_heads, (H // kv_heads) * q, d)
    scores = (grouped @ key.transpose(2, 3)).float().reshape(B, H, q, K) * scale  # (B, heads, q, K)
    if mask is None and q > 1:  # plain causal: query i sits at position K - q + i (q == 1 sees all)
        causal = torch.ones(q, K, dtype=torch.bool, device=scores.device).tril(K - q)
        scores = scores.masked_fill(~causal, float("-inf"))
    elif mask is not None and mask.dtype == torch.bool:
        scores = scores.masked_fill(~mask[:, :, -q:, :K], float("-inf"))
    elif mask is not None:
        scores = scores + mask[:, :, -q:, :K].float()
    return torch.softmax(scores, dim=-1)


def _bevlm_attention(module, query, key, value, attention_mask, dropout=0.0, scaling=None, **kwargs):
    capture: AttentionCapture | None = kwargs.pop("bev_capture", None)
    scale = module.scaling if scaling is None else scaling
    if kwargs.get("output_attentions"):
        weights = _attention_weights(module, query, key, attention_mask, scale)  # (B, heads, q, K)
        out = weights.to(value.dtype) @ repeat_kv(value, module.num_key_value_groups)  # (B, heads, q, d)
        return out.transpose(1, 2).contiguous(), weights
    if capture is not None:
        last = _attention_weights(module, query[:, :, -1:], key, attention_mask, scale)  # (B, heads, 1, K)
        capture.rows[module.layer_idx] = last[:, :, 0, capture.keys]
        if query.shape[2] == 1:
            # A decoding step's one query: the captured row is its whole softmax, so the output is that
            # row times the values; a second pass over the keys (sdpa) would recompute the same row.
            B, H, _, K = last.shape
            kv_heads = value.shape[1]
            grouped = last.reshape(B, kv_heads, H // kv_heads, K).to(value.dtype)  # query heads by key head
            out = (grouped @ value).reshape(B, H, 1, value.shape[-1])  # (B, heads, 1, d)
            return out.transpose(1, 2).contiguous(), None
    return sdpa_attention_forward(
        module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs
    )


AttentionInterface.register(BEVLM_ATTENTION, _bevlm_attention)
AttentionMaskInterface.register(BEVLM_ATTENTION, sdpa_mask)


# ---------------------------------------------------------------------------------------------
# KV cache for answering. HF's DynamicLayer concatenates on every step, copying the whole cache (12 % of
# a SmolLM2 decode step at 700 keys); this layer writes into a buffer with room for the whole answer.


class PreallocatedLayer(DynamicLayer):
    """A full-attention KV layer in (B, kv_heads, capacity, head_dim) buffers; ``keys``/``values`` are
    views of the filled part. Whenever it runs out of room it makes ``reserve`` positions more."""

    def __init__(self, reserve: int):
        super().__init__()
        self.reserve = reserve
        self.length = 0

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs):
        if not self.is_initialized:
            self._key_buffer, self._value_buffer = key_states[..., :0, :], value_states[..., :0, :]
            self.device, self.is_initialized = key_states.device, True
        new = key_states.shape[-2]
        keys, values = self.make_room(new)
        keys[..., self.length : self.length + new, :] = key_states
        values[..., self.length : self.length + new, :] = value_states
        self.advance(new)
        return self.keys, self.values

    def make_room(self, new: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The (B, kv_heads, capacity, head_dim) buffers, grown where ``new`` more positions do not fit.
        The C decode step (``model.lm.packed.DecodeStep``) writes its token's key and value into them."""
        if self.length + new > self._key_buffer.shape[-2]:
            capacity = self.length + new + self.reserve
            self._key_buffer = self._grown(self._key_buffer, capacity)
            self._value_buffer = self._grown(self._value_buffer, capacity)
        return self._key_buffer, self._value_buffer

    def advance(self, new: int) -> None:
        """``new`` more positions of the buffers are filled."""
        self.length += new
        self.keys = self._key_buffer[..., : self.length, :]
        self.values = self._value_buffer[..., : self.length, :]

    def _grown(self, buffer: torch.Tensor, capacity: int) -> torch.Tensor:
        bigger = buffer.new_empty(*buffer.shape[:2], capacity, buffer.shape[-1])
        bigger[..., : self.length, :] = buffer[..., : self.length, :]
        return bigger

    def crop(self, tokens_to_remove: int) -> None:
        if tokens_to_remove > 0:
            raise ValueError("crop takes a negative number of tokens to remove")
        self.length = max(0, self.length + tokens_to_remove)
        if self.is_initialized:
            self.keys = self._key_buffer[..., : self.length, :]
            self.values = self._value_buffer[..., : self.length, :]


def answer_cache(
    config, reserve: int, prefix: list[tuple[torch.Tensor, torch.Tensor]] | None = None
) -> Cache:
    """A KV cache for one answer, with room for ``reserve`` positions beyond ``prefix`` (copied in).
    Models whose cache is not plain full attention everywhere (sliding windows) keep HF's layers."""
    dynamic = DynamicCache(config=config)
    if dynamic.layers and all(type(layer) is DynamicLayer for layer in dynamic.layers):
        cache: Cache = Cache(layers=[PreallocatedLayer(reserve) for _ in dynamic.layers])
    else:
        cache = dynamic
    for layer, (keys, values) in zip(cache.layers, prefix or [], strict=False):
        layer.update(keys, values)
    return cache


# ---------------------------------------------------------------------------------------------
# Public records


@dataclass(frozen=True)
class BevLmConfig:
    bev_channels: int = 128  # the encoder's output channels (BevEncoderConfig.embed_dim)
    bev_hw: tuple[int, int] = (50, 50)  # the encoder's output grid (rows, cols)
    projector: ProjectorConfig = ProjectorConfig()
    system_prompt: str = SYSTEM_PROMPT
    tokens: TokenSource = TokenSource.BEV
    # Image tokens only: the encoder's coarsest FPN level (h, w) per camera, and the per-camera grid it is
    # pooled to (None: unpooled). ``projector.downsample``/``token_grid`` then go unused.
    image_hw: tuple[int, int] = (7, 13)
    image_token_grid: tuple[int, int] | None = (3, 6)
    # Metres the encoder's grid covers along ego x and y: where each token lies, for ``BevLayout.VIEWS``.
    bev_xy_range: tuple[tuple[float, float], tuple[float, float]] = ((-51.2, 51.2), (-51.2, 51.2))
    bev_layout: BevLayout = BevLayout.RASTER
    # BEV tokens only: append the detection head's occupancy probabilities (OCCUPANCY_CHANNELS, one per
    # class and "moving") to the BEV features before the downsampler, so each token also says which
    # classes cover its cells. The BevLM is then built with that head.
    occupancy_tokens: bool = False


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class Answer:
    text: str
    tokens: list[str]  # each answer token decoded on its own, for display
    token_ids: list[int]  # the stop token is not included
    # (T, layers, heads, h, w) float32: softmax attention of the query that predicted each answer token,
    # over the token grid (``BevLM.token_grid``; a slice of rows that sum to 1 over all keys). None if
    # not captured.
    attention: torch.Tensor | None
    logprob: float  # sum of log p(token) over token_ids (greedy), the stop token excluded
    finished: bool  # True when the stop token ended the answer, False when max_new_tokens did


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class BevPrefix:
    """The KV cache of the prompt prefix (system, user header, ``<bev>``, BEV tokens, ``</bev>``) for one
    sample. Never mutated: each :meth:`BevLM.answer` works on a copy."""

    owner_id: int  # id() of the BevLM that built it
    layers: list[tuple[torch.Tensor, torch.Tensor]]  # per layer (keys, values): (1, kv_heads, P, head_dim)
    length: int  # P, prompt positions covered


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class ScoredAnswer:
    """Teacher-forced scores of given answer tokens (see :meth:`BevLM.score_answer`)."""

    logprobs: torch.Tensor  # (B, T) log p of each answer token
    # per layer (B, heads, L, L) softmax attention over the whole sequence; None unless requested
    attentions: tuple[torch.Tensor, ...] | None
    query_positions: torch.Tensor  # (T,) sequence index of the query that predicts each answer token
    bev_positions: torch.Tensor  # (N,) sequence index of each BEV token, in token-grid order
    # (B, L, hidden) the LLM's last hidden state (after its final norm, what the LM head reads); None
    # unless requested
    hidden: torch.Tensor | None = None
    sequence_ids: tuple[int, ...] = ()  # (L,) the scored sequence's token ids (BEV placeholders included)
    question_slice: slice | None = None  # sequence indices of the user's question text (no template)


class BevMarkers(nn.Module):
    """The learned input embeddings of ``<bev>`` (row 0) and ``</bev>`` (row 1)."""

    def __init__(self, init: torch.Tensor):  # (2, hidden)
        super().__init__()
        self.weight = nn.Parameter(init.detach().clone().float())


# ---------------------------------------------------------------------------------------------


class BevLM(nn.Module):
    """Encoder (a ``BevEncoder``, or any module mapping a batch to (B, C, H, W) for BEV tokens),
    downsampler (BEV tokens) or image tokenizer (image tokens), projector, frozen LLM."""

    def __init__(
        self,
        encoder: nn.Module | None,
        llm: LoadedLlm,
        config: BevLmConfig = BevLmConfig(),
        occupancy: DetectionHead | None = None,
    ):
        """``occupancy``: the detection head whose occupancy branch ``config.occupancy_tokens`` reads
        (trained and saved with the detection head, not as a BevLM module)."""
        super().__init__()
        self.config = config
        self.llm_info = llm
        self.encoder = encoder
        # Exactly one of the two is set, by ``config.tokens``.
        self.downsampler: TokenDownsampler | None = None
        self.image_tokenizer: ImageTokenizer | None = None
        if config.occupancy_tokens and (config.tokens is not TokenSource.BEV or occupancy is None):
            raise ValueError("occupancy tokens need BEV tokens and the detection head that reads them")
        self.occupancy = occupancy if config.occupancy_tokens else None
        if config.tokens is TokenSource.BEV:
            proj = config.projector
            channels = config.bev_channels + (len(OCCUPANCY_CHANNELS) if config.occupancy_tokens else 0)
            self.downsampler = TokenDownsampler(proj.downsample, channels, config.bev_hw, proj.token_grid)
            projector_in = self.downsampler.out_channels
        else:
            grid = config.image_token_grid
            if grid is not None and (grid[0] > config.image_hw[0] or grid[1] > config.image_hw[1]):
                raise ValueError(
                    f"image token grid {grid} is larger than the image features {config.image_hw}"
                )
            self.image_tokenizer = ImageTokenizer(ImageTokenConfig(config.bev_channels, grid))
            projector_in = config.bev_channels
            if config.bev_layout is not BevLayout.RASTER:
                raise ValueError("image tokens are laid out by camera already; bev_layout must be raster")
        self.projector = MlpProjector(projector_in, llm.hidden_size)
        self.llm = llm.model
        self.tokenizer = llm.tokenizer
        self._decode_head = llm.decode.head if llm.decode is not None else None
        self._decode_step = llm.decode.step if llm.decode is not None else None
        self._recheck_margin = llm.decode.recheck_margin if llm.decode is not None else 0.0
        self._decode_threads = llm.decode.threads if llm.decode is not None else None
        self.llm.requires_grad_(False)
        self.llm.eval()
        if self.llm.config._attn_implementation != BEVLM_ATTENTION:  # sdpa plus capture, see above
            self.llm.set_attn_implementation(BEVLM_ATTENTION)

        tok = self.tokenizer
        tok.add_tokens(
            [AddedToken(t, special=True, normalized=False) for t in (BEV_OPEN, BEV_CLOSE, BEV_CONTEXT)]
        )
        self.bev_open_id, self.bev_close_id, self.bev_context_id = tok.convert_tokens_to_ids(
            [BEV_OPEN, BEV_CLOSE, BEV_CONTEXT]
        )
        table = self.llm.get_input_embeddings().weight  # (V, hidden)
        self.bev_markers = BevMarkers(table.mean(dim=0, keepdim=True).expand(2, -1))
        self._build_prompt_layout()

    # ----- sizes

    @property
    def token_grid(self) -> tuple[int, int]:
        """(h, w) of the LLM tokens, h * w of them in sequence order. Image tokens: the six cameras'
        (h_c, w_c) grids stacked top to bottom in CAMERA_NAMES order, (6 * h_c, w_c)."""
        if self.config.tokens is TokenSource.BEV:
            return self.config.projector.token_grid
        h, w = self.config.image_token_grid or self.config.image_hw
        return len(CAMERA_NAMES) * h, w

    @property
    def num_bev_tokens(self) -> int:
        h, w = self.token_grid
        return h * w

    @property
    def num_layers(self) -> int:
        return int(self.llm.config.get_text_config().num_hidden_layers)

    @property
    def bev_positions(self) -> torch.Tensor:
        """(N,) the sequence index of each BEV token, in token-grid order (the same in every prompt), so
        ``x[..., model.bev_positions]`` reads a sequence axis as the token grid."""
        return self._bev_positions

    def train(self, mode: bool = True) -> BevLM:
        super().train(mode)
        self.llm.eval()  # frozen teacher: never dropout
        return self

    def trainable_modules(self) -> dict[str, nn.Module]:
        """What a checkpoint saves (the LLM is referenced by name and hash, not stored)."""
        modules: dict[str, nn.Module] = {}
        if self.downsampler is not None:
            modules["downsampler"] = self.downsampler
        if self.image_tokenizer is not None:
            modules["image_tokenizer"] = self.image_tokenizer  # its camera embedding is learned
        modules["projector"] = self.projector
        modules["bev_markers"] = self.bev_markers
        if self.encoder is not None:
            modules["encoder"] = self.encoder
        return modules

    # ----- BEV -> tokens

    def encode(
        self, batch, prev_bev: torch.Tensor | None = None, T_prev_ego_from_cur_ego=None
    ) -> torch.Tensor:
        """Camera batch -> what :meth:`tokens` takes: BEV features (B, C, H, W) through the encoder, or
        for image tokens the coarsest FPN level (B, 6, C, h, w) of its backbone. The image path reads
        the current images only, so it ignores ``prev_bev`` (history enters the BEV fusion alone)."""
        if self.encoder is None:
            raise RuntimeError("this BevLM has no encoder; pass its features to tokens() directly")
        if self.config.tokens is TokenSource.IMAGE:
            return self.encoder.image_features(batch.images)[-1]  # (B, 6, C, h, w)
        if prev_bev is None:
            return self.encoder(batch)
        return self.encoder(batch, prev_bev=prev_bev, T_prev_ego_from_cur_ego=T_prev_ego_from_cur_ego)

    def tokens(self, features: torch.Tensor) -> torch.Tensor:
        """:meth:`encode`'s features -> (B, N, hidden) LLM input tokens in sequence order: BEV (B, C, H, W)
        downsampled, row-major; or image features (B, 6, C, h, w) pooled, camera-major then row-major."""
        C = self.config.bev_channels
        if self.image_tokenizer is not None:
            h, w = self.config.image_hw
            if features.dim() != 5 or tuple(features.shape[1:]) != (len(CAMERA_NAMES), C, h, w):
                raise ValueError(
                    f"this BevLM reads image tokens: expected the coarsest image features (B, "
                    f"{len(CAMERA_NAMES)}, {C}, {h}, {w}) from encode(), got {tuple(features.shape)}"
                )
            tokens = self.image_tokenizer.level_tokens(features)  # (B, 6*h'*w', C)
            return self.projector(tokens).to(self._llm_dtype)  # (B, N, hidden)
        assert self.downsampler is not None
        H, W = self.config.bev_hw
        if features.dim() != 4 or tuple(features.shape[1:]) != (C, H, W):
            raise ValueError(f"expected BEV features (B, {C}, {H}, {W}), got {tuple(features.shape)}")
        if self.occupancy is not None:
            features = torch.cat(
                [features, self.occupancy.occupancy_probs(features)], dim=1
            )  # (B, C+11, H, W)
        grid = self.downsampler(features)  # (B, C', h, w)
        return self.projector(grid_to_tokens(grid)).to(self._llm_dtype)  # (B, N, hidden)

    # ----- prompt pieces

    def _bev_groups(self) -> list[tuple[str, np.ndarray]]:
        """(label text, row-major token indices) of each group of the BEV block, in prompt order."""
        n = self.num_bev_tokens
        if self.config.bev_layout is BevLayout.RASTER:
            return [("", np.arange(n))]
        (x_range, y_range), (h, w) = self.config.bev_xy_range, self.token_grid
        return [(f"{view}:", cells) for view, cells in view_groups(BevGrid(h, w, x_range, y_range))]

    def _build_prompt_layout(self) -> None:
        tok, n = self.tokenizer, self.num_bev_tokens
        groups = self._bev_groups()
        bev_block = (
            BEV_OPEN + "\n".join(label + BEV_CONTEXT * len(cells) for label, cells in groups) + BEV_CLOSE
        )
        if tok.chat_template:
            system = {"role": "system", "content": self.config.system_prompt}
            user = {"role": "user", "content": bev_block + "\n" + _QUESTION_SENTINEL}
            prompt = tok.apply_chat_template([system, user], tokenize=False, add_generation_prompt=True)
            full = tok.apply_chat_template(
                [system, user, {"role": "assistant", "content": _ANSWER_SENTINEL}], tokenize=False
            )
            if not full.startswith(prompt):
                raise ValueError("the chat template renders the assistant turn after a different prompt")
            answer_part = full[len(prompt) :]
        else:  # a base model: a plain format, BOS first when the tokenizer has one
            bos = tok.bos_token or ""
            prompt = f"{bos}{self.config.system_prompt}\n{bev_block}\n{_QUESTION_SENTINEL}\nAnswer:"
            answer_part = f" {_ANSWER_SENTINEL}{tok.eos_token or ''}"
        cut = prompt.index(BEV_CLOSE) + len(BEV_CLOSE)
        prefix_text, question_text = prompt[:cut], prompt[cut:]
        self._question_before, self._question_after = question_text.split(_QUESTION_SENTINEL)
        # Text the model writes before the answer proper (plain format: " "; ChatML: nothing).
        self._answer_before, answer_after = answer_part.split(_ANSWER_SENTINEL)

        self._prefix_ids = self._encode_template(prefix_text)
        if self._prefix_ids.count(self.bev_context_id) != n:
            raise ValueError("the tokenizer did not keep <BEV_CONTEXT> as one token")
        # The k-th placeholder of the prompt holds token-grid cell _slot_cells[k]; cell i sits at sequence
        # index _bev_positions[i].
        self._slot_cells = torch.from_numpy(np.concatenate([cells for _, cells in groups]))  # (N,)
        slots = torch.tensor([i for i, t in enumerate(self._prefix_ids) if t == self.bev_context_id])
        self._bev_positions = torch.empty_like(slots)
        self._bev_positions[self._slot_cells] = slots
        # The answer ends at the template's end-of-turn token (ChatML: <|im_end|>) or at EOS.
        end_ids = self._encode_template(answer_after)
        stop = {end_ids[0]} if end_ids else set()
        if tok.eos_token_id is not None:
            stop.add(int(tok.eos_token_id))
        if not stop:
            raise ValueError("the tokenizer has neither an end-of-turn token nor an EOS token")
        self._end_of_answer_id = end_ids[0] if end_ids else int(tok.eos_token_id)
        self._stop_ids = frozenset(stop)
        # Ids never to emit: our added tokens (inside the head of models with padded vocabularies).
        self._banned_ids = [
            i for i in (self.bev_open_id, self.bev_close_id, self.bev_context_id) if i < self._vocab
        ]

    def _encode_template(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False).input_ids)

    def _encode_user(self, text: str) -> list[int]:
        # Special-token strings typed by a user ("<BEV_CONTEXT>", "<|im_end|>") stay plain text.
        return list(self.tokenizer(text, add_special_tokens=False, split_special_tokens=True).input_ids)

    def question_ids(self, question: str) -> list[int]:
        return (
            self._encode_template(self._question_before)
            + self._encode_user(question)
            + self._encode_template(self._question_after)
        )

    def answer_ids(self, answer: str) -> list[int]:
        """Answer tokens plus the end-of-answer token (what the loss supervises)."""
        return self._encode_user(self._answer_before + answer) + [self._end_of_answer_id]

    @property
    def prefix_ids(self) -> list[int]:
        return list(self._prefix_ids)

    @property
    def _vocab(self) -> int:
        return int(self.llm.get_output_embeddings().weight.shape[0])

    @property
    def _llm_dtype(self) -> torch.dtype:
        return self.llm.get_input_embeddings().weight.dtype

    @property
    def _device(self) -> torch.device:
        return self.llm.get_input_embeddings().weight.device

    # ----- embeddings

    def _embed(self, ids: torch.Tensor, bev_tokens: torch.Tensor | None = None) -> torch.Tensor:
        """(B, L) ids -> (B, L, hidden); BEV tokens (B, N, hidden) replace the placeholders in order."""
        table = self.llm.get_input_embeddings()
        embeds = table(ids.clamp(max=table.num_embeddings - 1))  # added ids may lie past the table
        markers = self.bev_markers.weight.to(embeds.dtype)
        embeds = torch.where((ids == self.bev_open_id)[..., None], markers[0], embeds)
        embeds = torch.where((ids == self.bev_close_id)[..., None], markers[1], embeds)
        placeholder = ids == self.bev_context_id  # (B, L)
        if bev_tokens is None:
            if placeholder.any():
                raise ValueError("the sequence holds <BEV_CONTEXT> placeholders but no BEV tokens were given")
            return embeds
        B, N = bev_tokens.shape[:2]
        if ids.shape[0] != B or self.num_bev_tokens != N or not bool((placeholder.sum(1) == N).all()):
            raise ValueError(
                f"BEV tokens {tuple(bev_tokens.shape)} do not fit {int(placeholder.sum())} placeholders "
                f"in a batch of {ids.shape[0]} (expected {self.num_bev_tokens} per sequence)"
            )
        mask = placeholder[..., None].expand_as(embeds)
        in_prompt_order = bev_tokens[:, self._slot_cells.to(bev_tokens.device)]  # (B, N, hidden)
        return embeds.masked_scatter(mask, in_prompt_order.to(embeds.dtype))

    def _check_single(self, bev_tokens: torch.Tensor) -> None:
        if bev_tokens.dim() != 3 or bev_tokens.shape[0] != 1 or bev_tokens.shape[1] != self.num_bev_tokens:
            raise ValueError(
                f"expected BEV tokens (1, {self.num_bev_tokens}, hidden) for one sample, "
                f"got {tuple(bev_tokens.shape)}"
            )

    # ----- training loss

    def pack(
        self, questions: Sequence[str | Sequence[str]], answers: Sequence[str | Sequence[str]]
    ) -> PackedBatch:
        """Token ids, positions, block attention mask and labels for B samples, each holding one or more QA.

        Every QA of a sample follows the one shared BEV prefix, with the positions it would have alone
        (they restart after the prefix) and a mask letting it see the prefix and itself only. So a packed
        sequence scores each QA exactly as inference sees it, and a sample's image is encoded and its
        prefix run once for all its questions. (Plain causal packing would let later QA read earlier
        ones, which inference never does.)"""
        if len(questions) != len(answers):
            raise ValueError(f"{len(questions)} question lists but {len(answers)} answer lists")
        prefix = self._prefix_ids
        P = len(prefix)
        rows: list[tuple[list[int], list[int], list[int], list[int]]] = []
        for b, (qs, ans) in enumerate(zip(questions, answers, strict=True)):
            qs = [qs] if isinstance(qs, str) else list(qs)
            ans = [ans] if isinstance(ans, str) else list(ans)
            if len(qs) != len(ans) or not qs:
                raise ValueError(f"sample {b}: {len(qs)} questions but {len(ans)} answers")
            ids, pos, seg, labels = list(prefix), list(range(P)), [0] * P, [IGNORE_INDEX] * P
            for j, (q, a) in enumerate(zip(qs, ans, strict=True), start=1):
                q_ids, a_ids = self.question_ids(q), self.answer_ids(a)
                ids += q_ids + a_ids
                pos += range(P, P + len(q_ids) + len(a_ids))
                seg += [j] * (len(q_ids) + len(a_ids))
                labels += [IGNORE_INDEX] * len(q_ids) + a_ids
            rows.append((ids, pos, seg, labels))
        L = max(len(r[0]) for r in rows)
        pad_id = (
            self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else self._end_of_answer_id
        )

        def padded(i: int, fill: int) -> torch.Tensor:
            return torch.tensor([r[i] + [fill] * (L - len(r[i])) for r in rows], dtype=torch.long)

        ids, positions, segments, labels = (
            padded(0, pad_id),
            padded(1, 0),
            padded(2, -1),
            padded(3, IGNORE_INDEX),
        )
        causal = torch.ones(L, L, dtype=torch.bool).tril()
        same = segments[:, :, None] == segments[:, None, :]
        to_prefix = (segments == 0)[:, None, :].expand(-1, L, -1)
        allowed = causal & (same | to_prefix)  # (B, L, L); padding rows keep their diagonal: no empty rows
        return PackedBatch(
            ids=ids, positions=positions, allowed=allowed[:, None], labels=labels, segments=segments
        )

    def loss(
        self,
        bev_tokens: torch.Tensor,
        questions: Sequence[str | Sequence[str]],
        answers: Sequence[str | Sequence[str]],
        averaging: AnswerLoss = AnswerLoss.PER_TOKEN,
    ) -> torch.Tensor:
        """Cross-entropy of the answer tokens (each answer's end token included), averaged as
        ``averaging`` says: over all answer tokens, or per QA first and then over the QA.

        ``bev_tokens`` (B, N, hidden); ``questions[b]``/``answers[b]``: one string or a list of strings for
        sample b, packed into one sequence behind the sample's single BEV prefix (see :meth:`pack`)."""
        if bev_tokens.dim() != 3 or bev_tokens.shape[0] != len(questions):
            raise ValueError(f"BEV tokens {tuple(bev_tokens.shape)} for {len(questions)} samples")
        batch = self.pack(questions, answers).to(self._device)
        embeds = self._embed(batch.ids, bev_tokens)
        mask = batch.additive_mask(embeds.dtype)
        hidden = self.llm.model(
            inputs_embeds=embeds, attention_mask=mask, position_ids=batch.positions, use_cache=False
        ).last_hidden_state  # (B, L, hidden)
        b_idx, t_idx = (batch.labels != IGNORE_INDEX).nonzero(as_tuple=True)
        # Logits only where an answer token is predicted: the 49k-way head on ~1,000 positions would
        # cost more than the rest of the step.
        logits = self.llm.get_output_embeddings()(hidden[b_idx, t_idx - 1]).float()  # (T, V)
        if averaging is AnswerLoss.PER_TOKEN:
            return F.cross_entropy(logits, batch.labels[b_idx, t_idx])
        per_token = F.cross_entropy(logits, batch.labels[b_idx, t_idx], reduction="none")  # (T,)
        # One id per (sample, QA segment); segments are 1..n within a sample.
        qa_id = b_idx * (int(batch.segments.max()) + 1) + batch.segments[b_idx, t_idx]
        _, qa_index = torch.unique(qa_id, return_inverse=True)  # (T,) -> 0..Q-1
        num_qa = int(qa_index.max()) + 1
        sums = torch.zeros(num_qa, dtype=per_token.dtype, device=per_token.device).index_add(
            0, qa_index, per_token
        )
        counts = torch.bincount(qa_index, minlength=num_qa).to(per_token.dtype)
        return (sums / counts).mean()

    # ----- inference

    @torch.no_grad()
    def prefill(self, bev_tokens: torch.Tensor) -> BevPrefix:
        """Run the prompt prefix for one sample's BEV tokens (1, N, hidden) once; reuse it per question."""
        self._check_single(bev_tokens)
        ids = torch.tensor([self._prefix_ids], device=self._device)
        cache = DynamicCache(config=self.llm.config)
        self.llm.model(inputs_embeds=self._embed(ids, bev_tokens), cache=cache, use_cache=True)
        layers = [(layer.keys, layer.values) for layer in cache.layers]
        return BevPrefix(owner_id=id(self), layers=layers, length=ids.shape[1])

    @torch.no_grad()
    def answer(
        self,
        bev: torch.Tensor | BevPrefix,
        question: str,
        max_new_tokens: int = 32,
        capture_attention: bool = True,
        min_new_tokens: int = 0,
    ) -> Answer:
        """Greedy answer to ``question`` about one sample, given its BEV tokens (1, N, hidden) or a
        :class:`BevPrefix` of them (identical result, without re-running the prefix). The stop token
        is held back until ``min_new_tokens`` tokens are out (benchmarks time fixed-length answers)."""
        q_ids = self.question_ids(question)
        if isinstance(bev, BevPrefix):
            if bev.owner_id != id(self):
                raise ValueError("this BevPrefix was built by another BevLM")
            # The answer's cache starts as a copy of the prefix, so the prefix itself is never written.
            cache = answer_cache(self.llm.config, len(q_ids) + max_new_tokens, bev.layers)
            start = bev.length
            embeds = self._embed(torch.tensor([q_ids], device=self._device))
        else:
            self._check_single(bev)
            cache = answer_cache(self.llm.config, max_new_tokens)
            start = 0
            embeds = self._embed(torch.tensor([self._prefix_ids + q_ids], device=self._device), bev)

        head = self.llm.get_output_embeddings()
        token_ids: list[int] = []
        logprob = 0.0
        rows: list[torch.Tensor] = []
        finished = False
        step = self._decode_step

        # Where the C kernel's step takes the question too (after a cached prefix), the whole answer runs on
        # the decode threads: torch lowering and raising its thread count around every step cost more than
        # the step (11.5 against 18-26 ms a step, 3.5 against 5.5 ms for the head, caller on two threads).
        def fused_takes(tokens: int) -> bool:
            # One token, or the question's few after a cached prefix where the step takes many (the C
            # kernel's: each weight is read once for all of them, where the fp32 path reads 8 times the
            # bytes); a whole prompt of hundreds goes to the fp32 matmuls, which are faster there.
            return step is not None and (tokens == 1 or (step.takes_many and tokens <= FUSED_MAX_TOKENS))

        takes_all = step is not None and step.takes_many and fused_takes(embeds.shape[1])
        whole = self._decode_threads if takes_all else None
        with at_most_threads(whole):
            for _ in range(max_new_tokens):
                capture = (
                    AttentionCapture(self.num_layers, self._bev_positions) if capture_attention else None
                )
                masked = self._banned_ids + (list(self._stop_ids) if len(token_ids) < min_new_tokens else [])
                fused = fused_takes(embeds.shape[1])
                if fused:  # the fused 4-bit step
                    with at_most_threads(self._decode_threads):
                        hidden, rows_by_layer = step(
                            embeds[0], start, cache, capture.keys if capture else None
                        )
                        logits = self._decode_head.logits(hidden[0], masked)  # (V,) the fp32 head's choice
                    if capture is not None:
                        capture.rows = rows_by_layer
                    if self._near_tie(logits):  # the bf16 rounding could have swapped it: redo on fp32
                        self._decode_head.rechecks += 1
                        for layer in cache.layers:
                            layer.crop(-embeds.shape[1])  # the fused step's keys and values of these tokens
                        fused = False
                if not fused:
                    positions = torch.arange(start, start + embeds.shape[1], device=self._device)[None]
                    hidden = self.llm.model(
                        inputs_embeds=embeds,
                        position_ids=positions,
                        cache=cache,
                        use_cache=True,
                        bev_capture=capture,
                    ).last_hidden_state[:, -1]  # (1, hidden)
                    if self._decode_head is not None:  # per-layer packed linears: the fp32 head's choice
                        logits = self._decode_head.logits(hidden[0], masked)  # (V,)
                    else:
                        logits = head(hidden)[0].float()  # (V,)
                        logits[masked] = float("-inf")
                start += embeds.shape[1]
                next_id = int(torch.argmax(logits))
                if next_id in self._stop_ids:
                    finished = True
                    break
                token_ids.append(next_id)
                logprob += float(torch.log_softmax(logits, dim=-1)[next_id])
                if capture is not None:
                    rows.append(capture.stacked()[0])  # (layers, heads, N)
                embeds = self._embed(torch.tensor([[next_id]], device=self._device))

        attention = None
        if capture_attention:
            h, w = self.token_grid
            heads = int(self.llm.config.get_text_config().num_attention_heads)
            attention = (
                torch.stack(rows).reshape(len(rows), self.num_layers, heads, h, w).float().cpu()
                if rows
                else torch.zeros(0, self.num_layers, heads, h, w)
            )
        tok = self.tokenizer
        return Answer(
            text=tok.decode(token_ids, skip_special_tokens=True).strip(),
            tokens=[tok.decode([i]) for i in token_ids],
            token_ids=token_ids,
            attention=attention,
            logprob=logprob,
            finished=finished,
        )

    def _near_tie(self, logits: torch.Tensor) -> bool:  # (V,)
        if self._recheck_margin <= 0:
            return False
        best, second = logits.topk(2).values.tolist()
        return best - second < self._recheck_margin

    def score_answer(
        self,
        bev_tokens: torch.Tensor,
        question: str,
        answer_ids: Sequence[int],
        output_attentions: bool = False,
        output_hidden: bool = False,
    ) -> ScoredAnswer:
        """Teacher-forced log p of ``answer_ids`` (e.g. ``Answer.token_ids``) after the prompt, for B
        variants of one sample's BEV tokens (B, N, hidden). Grad mode is the caller's (attribution
        differentiates through it). With ``output_attentions`` it runs eager attention and returns
        every layer's full attention matrices; with ``output_hidden``, the last hidden state at every
        position (what token activation maps read through the LM head)."""
        if not answer_ids:
            raise ValueError("no answer tokens to score")
        B = bev_tokens.shape[0]
        q_ids = self.question_ids(question)
        seq = self._prefix_ids + q_ids + list(answer_ids)
        first = len(self._prefix_ids) + len(q_ids)  # sequence index of the first answer token
        ids = torch.tensor([seq] * B, device=self._device)
        embeds = self._embed(ids, bev_tokens)
        out = self.llm.model(inputs_embeds=embeds, use_cache=False, output_attentions=output_attentions)
        query_positions = torch.arange(first - 1, len(seq) - 1, device=self._device)  # (T,)
        logits = self.llm.get_output_embeddings()(
            out.last_hidden_state[:, query_positions]
        ).float()  # (B, T, V)
        logits[..., self._banned_ids] = float("-inf")
        targets = torch.tensor(list(answer_ids), device=self._device)
        logprobs = torch.log_softmax(logits, dim=-1).gather(-1, targets.expand(B, -1)[..., None])[..., 0]
        return ScoredAnswer(
            logprobs=logprobs,
            attentions=tuple(out.attentions) if output_attentions else None,
            query_positions=query_positions,
            bev_positions=self._bev_positions,
            hidden=out.last_hidden_state if output_hidden else None,
            sequence_ids=tuple(seq),
            question_slice=slice(
                len(self._prefix_ids) + len(self._encode_template(self._question_before)),
                first - len(self._encode_template(self._question_after)),
            ),
        )


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class PackedBatch:
    ids: torch.Tensor  # (B, L) token ids, placeholders included
    positions: torch.Tensor  # (B, L) position ids (restart after the prefix for each QA)
    allowed: torch.Tensor  # (B, 1, L, L) bool, True where a query may attend a key
    labels: torch.Tensor  # (B, L) answer token ids, IGNORE_INDEX elsewhere
    segments: torch.Tensor  # (B, L) 0 for the prefix, j for the j-th QA, -1 for padding

    def to(self, device: torch.device) -> PackedBatch:
        tensors = (self.ids, self.positions, self.allowed, self.labels, self.segments)
        return PackedBatch(*(t.to(device) for t in tensors))

    def additive_mask(self, dtype: torch.dtype) -> torch.Tensor:
        """(B, 1, L, L) float: 0 where allowed, the dtype's min elsewhere (eager and sdpa both take it)."""
        zero = torch.zeros((), dtype=dtype, device=self.allowed.device)
        return torch.where(self.allowed, zero, torch.finfo(dtype).min)
