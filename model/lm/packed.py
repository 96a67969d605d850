"""Weight-only 4-bit linears for answering on the CPU: a frozen LLM's linear layers computed from 4-bit
groups when a call carries few tokens (decoding), and from their dense weights otherwise.

Decoding one token reads every weight of the LLM once, so its speed is set by the bytes of weight it
reads: fp32 weights cost 4 bytes each, the 4-bit form 0.5 plus a bf16 scale and zero per group of
:data:`GROUP_SIZE` (0.625 bytes a weight in all). The kernel is torch's own
``aten._weight_int4pack_mm_for_cpu`` on the ``aten._convert_weight_to_int4pack_for_cpu`` layout: per
group of 32 weights along K, 4-bit values ``q`` in [0, 15] with a scale ``s`` and a zero ``z``, and
``w = (q - 8) * s + z``. A GGUF Q4_1 block (``w = d * q + m``) is exactly that form with ``s = d`` and
``z = m + 8 d``: with fp32 scales the kernel reproduces the file's dequantized weights bit for bit.
On x86, though, only the bf16 kernel is vectorized (fp32 and fp16 take a scalar loop several times
slower than the dense fp32 matmul), so the packed path runs in bf16: scales, zeros, activations and the
kernel's output are rounded to bf16 (8-bit mantissa) around an fp32 accumulation. Answers therefore
agree with the fp32 path token for token only most of the time; ``bench/qa_latency.py`` measures how
often.

The dense weights stay (shared, not copied): prefill, teacher-forced scoring and anything that needs
gradients use them, so those calls are exactly the fp32 path. A call switches by its token count:
the bf16 kernel's cost grows with the tokens (it dequantizes the weights again for every 4 of them)
while the fp32 matmul's barely does, so the packed form wins up to :data:`DECODE_MAX_TOKENS` tokens
and loses beyond (one AVX2 core, SmolLM2's 210 linears: 23 vs 52 ms at 1 token, 80 vs 93 ms at 8,
120 vs 108 ms at 12).

A Llama-family model (Llama, Qwen2: SmolLM2 and the usual ``--llm DIR`` choices) decodes through
:class:`DecodeStep` instead: the same arithmetic with q/k/v and gate/up stacked into one kernel call each
(4 calls a layer, not 7) and without HF's per-module code around them, which cost as much as the kernel
itself in a decoding step. Its linears then stay plain ``nn.Linear`` layers, so every call with more
than one token (prefill, the question's tokens) runs on the dense weights. Other models keep the
per-layer :class:`PackedLinear` path.

Where a C compiler is present (the default install's machines), the fused step is instead one call of
``model.lm.q4_kernel`` for the whole decoder: Q4_1's own float16 scales, each input rounded once to 15
bits of its group's largest value, everything else float32, attention on the answer's KV buffers. It is
both closer to the fp32 path (logits within ~0.01 on SmolLM2, against ~0.2 for the bf16 kernel) and
faster (no per-operation dispatch). torch's int4 kernel stays for machines without a compiler and as
the ``c_kernel=False`` choice of the LLM specs.

The LM head is the largest single read of a step (SmolLM2: 49,152 x 576 fp32, 113 MB, 9.5 ms of a
~60 ms token on two cores). Its weights stay fp32 (SmolLM2's GGUF stores them, tied to the embeddings,
as Q8_0, which the 4-bit form cannot hold), and a rounded head alone flips greedy choices (a step of
1/16 at a logit of 16: on 21 answers, 4-bit layers with an fp32 head matched the fp32 path's tokens in
19, with a bf16 head in 14). :class:`DecodeHead` reads an int8 copy (one bf16 scale per row, a quarter
of the bytes; torch's ``aten._weight_int8pack_mm``) to find the :data:`HEAD_CANDIDATES` tokens with the
highest upper bounds, rescores them on the fp32 rows, and proves with each row's own error bound that no
other token can beat the best of them; where the bounds cannot, it runs the fp32 head. Its greedy choice
is therefore the fp32 head's.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from transformers import PreTrainedModel

# GROUP_SIZE: weights per scale and zero (minimum), along K: GGUF's Q4_1 block, for both kernels.
from model.lm.q4_kernel import GROUP_SIZE, Q4Kernel, Q4Layer, Q4Matrix, Q4Shape

# Calls with more tokens than this use the dense weights (see the module docstring).
DECODE_MAX_TOKENS = 8
# The kernel's layout packs N in blocks of 16 rows (a full block is 32 or 64, by CPU).
_N_MULTIPLE = 16
# int4pack's inner K tiling; the CPU kernel accepts any of 2, 4, 8 and reads the same values.
_INNER_K_TILES = 2
# Tokens the int8 head hands to the fp32 rows; more only widen the margin the bounds have to beat.
HEAD_CANDIDATES = 64
# A fused step whose best two logits lie closer than this is run again on the fp32 weights (see
# :attr:`DecodeWeights.recheck_margin`): the bf16 rounding moves SmolLM2's logits by a few hundredths,
# enough to swap a near tie, and a swapped token changes the rest of the answer.
RECHECK_MARGIN = 0.1
# The same for the C kernel's step (model.lm.q4_kernel), whose only rounding is each input's to 15 bits
# of its group's largest value: on SmolLM2 its logits moved by at most 0.0093 (median 0.0065) over 30
# steps of two answers, against 0.21 for the bf16 kernel, so a tie closer than 0.05 is the only kind a
# step could swap.
KERNEL_RECHECK_MARGIN = 0.05
# Threads a fused decoding step runs on (fewer than the caller's only). A step is a few hundred small
# operations, and under OMP_WAIT_POLICY=PASSIVE (the server's and the benches' setting, so that an idle
# server does not spin) each parallel region wakes the sleeping second thread and waits for it: on a
# 2-core machine the step decoded 44.9 tokens/s on one thread against 24.4 on two
# (``bench/qa_latency.py --threads 1`` / ``--threads 2`` one after the other, quiet), while prefill keeps
# the caller's threads, where two win (625 BEV tokens: 1.32 s against 1.99 s).
DECODE_THREADS = 1
# Rounding to bf16 (8 significant bits) moves a value by at most 2^-9 of itself. The int8 head's logit
# for row r is sum_i bf16(x_i) q_ri s_r (exact products, fp32 accumulation), rounded to bf16. Against the
# fp32 logit sum_i x_i w_ri it errs by at most |x| |w_r - s_r q_r| (the row's quantization error,
# Cauchy-Schwarz) + 2^-9 |x| |s_r q_r| (the input's rounding) + 2^-9 of the output (its rounding). The
# two rounding terms are doubled for the fp32 accumulation's own error and any kernel that rounds once
# more.
_BF16_INPUT_ERROR = 2.0**-8
_BF16_OUTPUT_ERROR = 2.0**-8


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class Int4Groups:
    """A (N, K) weight as ``w = scale * q + minimum``, one scale and minimum per group of 32 along K."""

    q: torch.Tensor  # (N, K) uint8 in [0, 15]
    scale: torch.Tensor  # (N, K // GROUP_SIZE) float32
    minimum: torch.Tensor  # (N, K // GROUP_SIZE) float32

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.q.shape[0]), int(self.q.shape[1])

    def dequantize(self) -> torch.Tensor:
        """(N, K) float32, computed as GGUF's own dequantization does (d * q + m in float32)."""
        N, K = self.shape
        groups = self.q.reshape(N, K // GROUP_SIZE, GROUP_SIZE).float()  # (N, G, 32)
        return (groups * self.scale[..., None] + self.minimum[..., None]).reshape(N, K)

    @staticmethod
    def stacked(parts: Sequence[Int4Groups]) -> Int4Groups:
        """Several weights with the same K as one (sum of N, K): the rows of each in turn."""
        return Int4Groups(
            q=torch.cat([p.q for p in parts]),
            scale=torch.cat([p.scale for p in parts]),
            minimum=torch.cat([p.minimum for p in parts]),
        )

    @staticmethod
    def quantize(weight: torch.Tensor) -> Int4Groups:
        """Asymmetric 4-bit groups of a dense (N, K) weight: each group's minimum and (max - min) / 15
        steps, the rounding Q4_1 uses. For weights that come without 4-bit integers of their own."""
        N, K = weight.shape
        groups = weight.detach().float().reshape(N, K // GROUP_SIZE, GROUP_SIZE)  # (N, G, 32)
        # float16 scales and minimums, as Q4_1 stores them (and model.lm.q4_kernel holds them), chosen
        # before the integers so that the integers are the best for the values the kernels multiply by.
        low = groups.amin(-1).to(torch.float16).float()  # (N, G)
        scale = ((groups.amax(-1) - low) / 15).to(torch.float16).float()
        # A constant group has no step: q = 0 and the minimum give it back exactly.
        inverse = torch.where(scale > 0, 1 / scale, torch.zeros_like(scale))
        q = ((groups - low[..., None]) * inverse[..., None]).round().clamp(0, 15)
        return Int4Groups(q=q.to(torch.uint8).reshape(N, K), scale=scale, minimum=low)


def packable(linear: nn.Linear) -> bool:
    """Whether the int4pack kernel takes this layer's shape (K in whole groups, N in blocks of 16)."""
    return linear.in_features % GROUP_SIZE == 0 and linear.out_features % _N_MULTIPLE == 0


def _wants_dense(x: torch.Tensor) -> bool:
    """Many tokens (prefill, scoring) or a gradient to carry: the dense fp32 weights."""
    tokens = x.numel() // x.shape[-1]
    return tokens > DECODE_MAX_TOKENS or (torch.is_grad_enabled() and x.requires_grad)


def _int4pack(groups: Int4Groups) -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel's form of ``groups``: (N, K // 2) uint8 values and (K // 32, N, 2) bf16 scales and zeros."""
    packed = torch.ops.aten._convert_weight_to_int4pack_for_cpu(groups.q.to(torch.int32), _INNER_K_TILES)
    zero = groups.minimum + 8 * groups.scale  # the kernel subtracts 8 from q: w = (q - 8) s + z
    scales_and_zeros = torch.stack([groups.scale.t(), zero.t()], dim=-1)  # (K // 32, N, 2)
    return packed, scales_and_zeros.to(torch.bfloat16).contiguous()


def _int4pack_nbytes(packed: torch.Tensor, scales_and_zeros: torch.Tensor) -> int:
    """Memory of the kernel's form, which is also what one call reads."""
    return packed.numel() + scales_and_zeros.numel() * scales_and_zeros.element_size()


def _int4pack_mm(x: torch.Tensor, packed: torch.Tensor, scales_and_zeros: torch.Tensor) -> torch.Tensor:
    """(M, K) float -> (M, N) bf16 through the kernel; the input goes to bf16 with contiguous rows, as
    the kernel requires (one conversion does both)."""
    flat = x.to(torch.bfloat16, memory_format=torch.contiguous_format)
    return torch.ops.aten._weight_int4pack_mm_for_cpu(flat, packed, GROUP_SIZE, scales_and_zeros)


class PackedLinear(nn.Module):
    """A frozen linear layer with its 4-bit groups packed beside the dense weight it came from."""

    def __init__(self, dense: nn.Linear, groups: Int4Groups):
        super().__init__()
        if groups.shape != tuple(dense.weight.shape) or not packable(dense):
            raise ValueError(
                f"cannot pack a {tuple(dense.weight.shape)} linear from {groups.shape} 4-bit groups "
                f"(K must be a multiple of {GROUP_SIZE}, N of {_N_MULTIPLE})"
            )
        self.in_features, self.out_features = dense.in_features, dense.out_features
        # The same Parameter objects: the state dict, the content hash and the dense path are unchanged.
        self.weight = dense.weight
        self.bias = dense.bias
        packed, scales_and_zeros = _int4pack(groups)
        # Not persistent: derived from the weight, so checkpoints and state dicts never carry them.
        self.register_buffer("packed", packed, persistent=False)  # (N, K // 2) uint8
        self.register_buffer("scales_and_zeros", scales_and_zeros, persistent=False)  # (K // 32, N, 2)

    @property
    def packed_bytes(self) -> int:
        return _int4pack_nbytes(self.packed, self.scales_and_zeros)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (..., K) -> (..., N)
        if _wants_dense(x):
            return F.linear(x, self.weight, self.bias)
        out = _int4pack_mm(x.reshape(-1, self.in_features), self.packed, self.scales_and_zeros)
        out = out.to(x.dtype).reshape(*x.shape[:-1], self.out_features)  # (..., N)
        return out if self.bias is None else out + self.bias


class DecodeHead:
    """Greedy decoding's LM head: the fp32 head's argmax from an int8 read of the weights (module
    docstring). ``weight`` is the model's fp32 head weight (V, hidden), shared, not copied."""

    def __init__(self, weight: torch.Tensor) -> None:
        self.weight = weight.detach()
        w = self.weight.float()
        # One scale per row, rounded to the bf16 the kernel takes before the integers are chosen, so
        # the integers are the best for the scale it multiplies by; a zero row keeps q = 0.
        scale = (w.abs().amax(dim=1) / 127).to(torch.bfloat16)  # (V,)
        s = scale.float()[:, None]  # (V, 1)
        q = torch.where(s > 0, w / torch.where(s > 0, s, 1), 0).round().clamp(-127, 127)  # (V, hidden)
        self.weight_int8 = q.to(torch.int8)
        self.scale = scale
        w_int8 = q * s  # (V, hidden) what the kernel reads, exactly (int8 x bf16 fits fp32)
        # Per row: |logit - int8 logit| <= |x| * row_error + _BF16_OUTPUT_ERROR * |int8 logit|.
        self.row_error = (w - w_int8).norm(dim=1) + _BF16_INPUT_ERROR * w_int8.norm(dim=1)  # (V,)
        self.steps = 0
        self.fallbacks = 0  # steps where the bounds could not rule out the other tokens
        self.rechecks = 0  # steps whose near tie was decided again on the fp32 weights (BevLM.answer)

    @property
    def added_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.weight_int8, self.scale, self.row_error))

    @property
    def bytes_per_token(self) -> int:
        """The int8 read, its bounds and the candidates' fp32 rows (a fallback reads the fp32 head too)."""
        return self.added_bytes + HEAD_CANDIDATES * self.weight.shape[1] * self.weight.element_size()

    def read(self, hidden: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # (hidden,) -> 2 x (V,)
        """The int8 read's logits and, per token, an upper bound on the fp32 head's logit (float32)."""
        x = hidden.float()[None]  # (1, hidden)
        approx = torch.ops.aten._weight_int8pack_mm(x.to(torch.bfloat16), self.weight_int8, self.scale)
        approx = approx[0].float()  # (V,)
        return approx, approx + approx.abs() * _BF16_OUTPUT_ERROR + self.row_error * float(x.norm())

    def logits(self, hidden: torch.Tensor, masked: list[int]) -> torch.Tensor:  # (hidden,) -> (V,)
        """float32 logits whose argmax is the fp32 head's with ``masked`` ids at -inf: the candidates'
        values are the fp32 head's, the others the int8 read's (close, for the log-probability)."""
        self.steps += 1
        x = hidden.float()  # (hidden,)
        approx, upper = self.read(x)
        approx[masked] = float("-inf")
        upper[masked] = float("-inf")
        top_upper, top = upper.topk(HEAD_CANDIDATES)
        exact = F.linear(x, self.weight[top])  # (K,) the fp32 head's values
        # Every token outside the candidates has an fp32 logit of at most its upper bound, which is at
        # most top_upper[-1]; below the best candidate, none of them can be the argmax.
        if not float(top_upper[-1]) < float(exact.max()):
            self.fallbacks += 1
            full = F.linear(x, self.weight)
            full[masked] = float("-inf")
            return full
        approx[top] = exact
        return approx


# ---------------------------------------------------------------------------------------------
# One decoding step, fused


def stacked_bias(linears: Sequence[nn.Linear]) -> torch.Tensor | None:
    """The biases of linears stacked along N, float32; None when none has one."""
    biases = [linear.bias for linear in linears]
    if all(b is None for b in biases):
        return None
    return torch.cat(  # a part without a bias adds zeros (Qwen2: q, k, v have one, o none)
        [
            b.detach().float() if b is not None else torch.zeros(linear.out_features)
            for b, linear in zip(biases, linears, strict=True)
        ]
    )


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class PackedMatrix:
    """The linears that read the same input (q, k and v; gate and up), stacked along N in the kernel's
    form: one kernel call instead of three or two."""

    packed: torch.Tensor  # (N, K // 2) uint8
    scales_and_zeros: torch.Tensor  # (K // 32, N, 2) bfloat16
    bias: torch.Tensor | None  # (N,) float32, or None

    @staticmethod
    def of(linears: Sequence[nn.Linear], groups: Sequence[Int4Groups]) -> PackedMatrix:
        packed, scales_and_zeros = _int4pack(Int4Groups.stacked(groups))
        return PackedMatrix(packed, scales_and_zeros, stacked_bias(linears))

    @property
    def nbytes(self) -> int:
        return _int4pack_nbytes(self.packed, self.scales_and_zeros)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:  # (1, K) -> (1, N) bfloat16, or float32 with a bias
        # The kernel's bf16 output goes on as it is: the float32 operation that reads it next (the bias,
        # the residual add, the rotary) promotes it exactly, without a conversion of its own.
        out = _int4pack_mm(x, self.packed, self.scales_and_zeros)
        return out if self.bias is None else out + self.bias


@dataclass(frozen=True, eq=False)  # holds tensors: compare by identity
class _LayerWeights:
    """One decoder layer's matrices, in torch's int4 form (PackedMatrix) or the C kernel's (Q4Matrix)."""

    qkv: PackedMatrix | Q4Matrix  # (H + 2 KV) * head_dim rows: q, then k, then v
    o: PackedMatrix | Q4Matrix
    gate_up: PackedMatrix | Q4Matrix  # 2 * intermediate rows: gate, then up
    down: PackedMatrix | Q4Matrix
    input_norm: torch.Tensor  # (hidden,) RMSNorm weights
    post_attention_norm: torch.Tensor
    eps: float


# The decoder-layer linears a fused step holds, as HF's Llama and Qwen2 name them.
FUSED_LINEARS = (
    "self_attn.q_proj",
    "self_attn.k_proj",
    "self_attn.v_proj",
    "self_attn.o_proj",
    "mlp.gate_proj",
    "mlp.up_proj",
    "mlp.down_proj",
)
FUSED_MODEL_TYPES = ("llama", "qwen2")


def fused_step_problem(model: PreTrainedModel) -> str | None:
    """Why :class:`DecodeStep` cannot decode ``model`` (None when it can). It computes what HF's Llama
    and Qwen2 decoder layers compute: pre-norm RMSNorm, rotary q/k, full causal attention, SiLU-gated MLP."""
    config = model.config
    if config.model_type not in FUSED_MODEL_TYPES:
        return f"model type {config.model_type!r} (the fused step knows {', '.join(FUSED_MODEL_TYPES)})"
    if getattr(config, "hidden_act", None) != "silu":
        return f"activation {config.hidden_act!r}, not silu"
    if any(t != "full_attention" for t in getattr(config, "layer_types", None) or ()):
        return "sliding-window layers"
    for i, layer in enumerate(model.model.layers):
        for name in FUSED_LINEARS:
            linear = layer.get_submodule(name)
            if not isinstance(linear, nn.Linear) or not packable(linear):
                return f"layer {i} {name}: not a linear the kernel takes"
    return None


class DecodeStep:
    """One token through a Llama-family decoder on its 4-bit weights, without HF's per-module code.

    A decoding step is one query: it is bound by the weight reads (the kernel, 4 calls a layer with q/k/v
    and gate/up stacked) and by the few hundred small tensor operations around them, whose dispatch
    costs as much again in HF's modules (layer hooks, mask building, per-layer rotary, cache
    bookkeeping, 7 kernel calls a layer). This step runs the same arithmetic as the per-layer
    :class:`PackedLinear` path: the residual stream, the norms, the attention and the MLP's gating in
    float32, the kernel's inputs and outputs in bf16. Its attention row over the keys is the softmax that
    makes the output, so capturing it costs nothing extra. The answer's KV cache is HF's, written
    through its layers' ``update``."""

    def __init__(
        self, model: PreTrainedModel, groups: Mapping[str, Int4Groups], kernel: Q4Kernel | None = None
    ):
        problem = fused_step_problem(model)
        if problem is not None:
            raise ValueError(f"no fused decode step: {problem}")
        config = model.config
        decoder = model.model
        self.heads = int(config.num_attention_heads)
        self.kv_heads = int(config.num_key_value_heads)
        first = decoder.layers[0].self_attn
        self.head_dim = int(first.head_dim)
        scaling = float(first.scaling)
        # The attention's scaling rides on the queries' rows of cos and sin (see __call__).
        self.row_scale = torch.ones(self.heads + self.kv_heads, 1)  # (H + KV, 1)
        self.row_scale[: self.heads] = scaling
        self.intermediate = int(config.intermediate_size)
        self.rotary = decoder.rotary_emb
        self.norm = decoder.norm
        self.layers: list[_LayerWeights] = []
        for i, layer in enumerate(decoder.layers):

            def matrix(*names: str, layer=layer, i=i) -> PackedMatrix | Q4Matrix:
                linears = [layer.get_submodule(n) for n in names]
                parts = [groups[f"model.layers.{i}.{n}"] for n in names]
                if kernel is None:
                    return PackedMatrix.of(linears, parts)
                stacked = Int4Groups.stacked(parts)
                return Q4Matrix(kernel, stacked.q, stacked.scale, stacked.minimum, stacked_bias(linears))

            self.layers.append(
                _LayerWeights(
                    qkv=matrix("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"),
                    o=matrix("self_attn.o_proj"),
                    gate_up=matrix("mlp.gate_proj", "mlp.up_proj"),
                    down=matrix("mlp.down_proj"),
                    input_norm=layer.input_layernorm.weight.detach().float().contiguous(),
                    post_attention_norm=layer.post_attention_layernorm.weight.detach().float().contiguous(),
                    eps=float(layer.input_layernorm.variance_epsilon),
                )
            )

        # With the C kernel the whole step is one call (q4_kernel.c: q4_decode_step) on these structs.
        self.kernel = kernel
        self._lock = threading.Lock()
        self._shape = self._structs = None
        if kernel is not None:
            self._shape = Q4Shape(
                hidden=int(config.hidden_size), heads=self.heads, kv_heads=self.kv_heads,
                head_dim=self.head_dim, intermediate=self.intermediate, scaling=scaling,
            )  # fmt: skip
            self._structs = (Q4Layer * len(self.layers))(
                *[
                    Q4Layer(
                        qkv=ly.qkv.struct,
                        o=ly.o.struct,
                        gate_up=ly.gate_up.struct,
                        down=ly.down.struct,
                        input_norm=ly.input_norm.data_ptr(),
                        post_norm=ly.post_attention_norm.data_ptr(),
                        eps=ly.eps,
                    )  # fmt: skip
                    for ly in self.layers
                ]
            )

    @property
    def nbytes(self) -> int:
        return sum(m.nbytes for ly in self.layers for m in (ly.qkv, ly.o, ly.gate_up, ly.down))

    @property
    def kernel_name(self) -> str:
        return self.kernel.description if self.kernel is not None else "torch int4pack (bf16)"

    def __call__(
        self, x: torch.Tensor, position: int, cache, capture_keys: torch.Tensor | slice | None = None
    ) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """``x`` (1, hidden) float32, the input embedding of the token at ``position``; ``cache`` the
        answer's KV cache, extended by this token. Returns the last hidden state (1, hidden), after the
        final norm, and with ``capture_keys`` each layer's attention over those keys, (1, heads, len)."""
        if self.kernel is not None:
            return self._kernel_step(x, position, cache, capture_keys)
        if x.shape[-2] != 1:
            raise ValueError("torch's fused step takes one token a call")
        H, KV, D = self.heads, self.kv_heads, self.head_dim
        hidden, half = x.shape[-1], D // 2
        cos, sin = self.rotary(x, torch.tensor([[position]]))  # (1, 1, D) each
        # Once a step, not once a layer: rotate_half(v) * sin is v with its halves swapped times sin with
        # its first half negated, and the attention's scaling rides on the queries' cos and sin (q's
        # rows), so the scores need no multiply of their own.
        sin = torch.cat((-sin[0, :, :half], sin[0, :, half:]), dim=-1)  # (1, D)
        cos, sin = cos[0] * self.row_scale, sin * self.row_scale  # (H + KV, D)
        rows: list[torch.Tensor] | None = [] if capture_keys is not None else None
        for layer, kv_layer in zip(self.layers, cache.layers, strict=True):
            h = F.rms_norm(x, (hidden,), layer.input_norm, layer.eps)
            qkv = layer.qkv(h)[0]  # ((H + 2 KV) D,)
            qk = qkv[: (H + KV) * D].view(H + KV, D)
            qk = qk * cos + qk.view(H + KV, 2, half).flip(1).view(H + KV, D) * sin  # rotary, q and k at once
            q, k = qk[:H], qk[H:]  # q already scaled
            v = qkv[(H + KV) * D :].view(KV, D)
            keys, values = kv_layer.update(k.view(1, KV, 1, D), v.view(1, KV, 1, D))  # (1, KV, L, D)
            # Query heads grouped by the key head they share (GQA): the keys are never copied per head.
            scores = q.view(KV, H // KV, D) @ keys[0].transpose(1, 2)  # (KV, H // KV, L)
            weights = torch.softmax(scores, dim=-1)  # (KV, H // KV, L)
            if rows is not None:
                rows.append(weights.reshape(1, H, -1)[:, :, capture_keys])
            attended = (weights @ values[0]).reshape(1, H * D)
            x = x + layer.o(attended)
            h = F.rms_norm(x, (hidden,), layer.post_attention_norm, layer.eps)
            gate, up = layer.gate_up(h).split(self.intermediate, dim=-1)  # (1, intermediate) each, bf16
            x = x + layer.down(F.silu(gate.float()) * up)
        return self.norm(x), rows

    def _kernel_step(
        self, x: torch.Tensor, position: int, cache, capture_keys: torch.Tensor | slice | None
    ) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        """``x`` (T, hidden): T consecutive tokens in one call of ``q4_decode_step``, on the cache's own
        buffers (each layer needs ``make_room`` and ``advance``: ``model.lm.bevlm.PreallocatedLayer``,
        which BevLM's answers use). The last token's state and attention rows are returned."""
        assert self.kernel is not None and self._shape is not None
        kv_layers = cache.layers
        if not all(hasattr(layer, "make_room") for layer in kv_layers):
            raise TypeError("the C decode step writes into preallocated KV layers (bevlm.answer_cache)")
        tokens, hidden = x.shape[-2], x.shape[-1]
        H = self.heads
        positions = torch.arange(position, position + tokens)[None]  # (1, T)
        cos, sin = self.rotary(x, positions)  # (1, T, D) each
        cos, sin = cos[0].float().contiguous(), sin[0].float().contiguous()  # (T, D)
        length = kv_layers[0].length
        state = x.detach().float().reshape(tokens, hidden).clone()  # (T, hidden): becomes the last states
        if capture_keys is None:
            capture, rows = None, None
        else:
            capture = torch.arange(length + tokens)[capture_keys]  # (n,) int64 key positions
            rows = torch.empty(len(self.layers), 1, H, capture.numel())  # (layers, 1, heads, n)
        library = self.kernel.library
        scratch = torch.empty(
            int(library.q4_step_scratch(ctypes.byref(self._shape), length + tokens, tokens))
        )
        with self._lock:  # the structs carry this answer's cache pointers (a given-up worker may still run)
            for struct, kv_layer in zip(self._structs, kv_layers, strict=True):
                keys, values = kv_layer.make_room(tokens)  # (1, KV, capacity, D)
                if keys.dtype != torch.float32 or keys.shape[0] != 1 or kv_layer.length != length:
                    raise TypeError("the C decode step takes one answer's float32 KV buffers, all one length")
                if not (keys.is_contiguous() and values.is_contiguous()):
                    raise TypeError("the C decode step takes contiguous KV buffers")
                struct.keys, struct.values = keys.data_ptr(), values.data_ptr()
                struct.capacity = keys.shape[2]
            rc = library.q4_decode_step(
                state.data_ptr(), tokens, ctypes.byref(self._shape), self._structs, len(self.layers), length,
                cos.data_ptr(), sin.data_ptr(), 0 if capture is None else capture.data_ptr(),
                0 if capture is None else capture.numel(), 0 if rows is None else rows.data_ptr(),
                scratch.data_ptr(),
            )  # fmt: skip
        if rc != 0:
            raise RuntimeError(f"{self.kernel.description} refused this step (model shape or cache room)")
        for kv_layer in kv_layers:
            kv_layer.advance(tokens)
        return self.norm(state[-1:]), (None if rows is None else list(rows))

    @property
    def takes_many(self) -> bool:
        """Whether one call takes several tokens (the C kernel's step; torch's takes one)."""
        return self.kernel is not None


@dataclass(frozen=True)
class DecodeWeights:
    """What packing did to a model: how many layers, the bytes one decoded token reads, and the memory the
    packed copies add beside the dense weights."""

    packed_linears: int  # decoder-layer linears in the 4-bit form
    dense_linears: int  # decoder-layer linears left dense (a shape the kernel does not take)
    bytes_per_token: int  # weight bytes one decoding step reads on the packed path, the fp32 head included
    added_bytes: int  # memory of the packed copies (4-bit values + bf16 scales and zeros, int8 head)
    source: str  # where the 4-bit values came from: "gguf" (the file's own integers) or "quantized"
    head: DecodeHead | None = field(default=None, compare=False)  # the greedy head
    # The fused step that decodes a token (Llama-family models); None: the per-layer PackedLinear path.
    step: DecodeStep | None = field(default=None, compare=False)
    why_not_fused: str | None = None  # why there is no fused step, where there is none
    # A fused step's choice is redone on the fp32 weights (the same KV cache) when its best two logits
    # lie closer than this: the few steps where the bf16 rounding could swap the greedy token pay for
    # one fp32 step each. 0: never.
    recheck_margin: float = RECHECK_MARGIN
    # Threads a fused step runs on, at most the caller's (see :data:`DECODE_THREADS`); None: the caller's.
    threads: int | None = DECODE_THREADS
    # Why the fused step runs on torch's int4 kernel and not model.lm.q4_kernel's (None where it does).
    why_no_kernel: str | None = None

    @property
    def kernel_name(self) -> str:
        """What multiplies a decoded token's decoder weights."""
        return self.step.kernel_name if self.step is not None else "torch int4pack (bf16), per layer"


@contextmanager
def at_most_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads lowered to ``n`` inside the block (never raised), then restored."""
    before = torch.get_num_threads()
    if n is None or n >= before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def pack_for_decode(
    model: PreTrainedModel,
    groups: Mapping[str, Int4Groups] | None = None,
    fused: bool = True,
    kernel: Q4Kernel | None = None,
) -> DecodeWeights:
    """The 4-bit decode path of ``model``: a :class:`DecodeStep` where its architecture allows and
    ``fused``; otherwise its decoder-layer linears swapped for :class:`PackedLinear`, in place. The LM
    head stays and is read through :class:`DecodeHead`.

    ``groups`` maps module names (``model.layers.0.self_attn.q_proj``) to the 4-bit values a quantized
    file stores; each must reproduce the layer's dense weight bit for bit (ValueError otherwise: the
    file and the loaded weights disagree). Layers without an entry stay dense (no fused step then).
    With ``groups`` None every packable layer is quantized from its own weight
    (:meth:`Int4Groups.quantize`). The dense weights stay either way: prefill, scoring and gradients
    use them. ``kernel``: the fused step runs on the C kernel (``model.lm.q4_kernel``) instead of torch's
    int4 one."""
    linears = [
        (name, module)
        for name, module in model.named_modules()
        if isinstance(module, nn.Linear) and ".layers." in f".{name}"
    ]
    sources: dict[str, Int4Groups] = {}
    for name, linear in linears:
        if groups is None:
            source = Int4Groups.quantize(linear.weight) if packable(linear) else None
        else:
            source = groups.get(name)
            if source is not None and not torch.equal(source.dequantize(), linear.weight.detach()):
                raise ValueError(f"{name}: the file's 4-bit values do not reproduce the loaded weight")
        if source is not None:
            sources[name] = source
    head = DecodeHead(model.get_output_embeddings().weight)
    source_kind = "quantized" if groups is None else "gguf"
    why_not = fused_step_problem(model) if fused else "not asked for (fused=False)"
    if why_not is None and len(sources) < len(linears):
        why_not = f"{len(linears) - len(sources)} decoder linears have no 4-bit form"
    if why_not is None:
        why_no_kernel = None
        try:
            step = DecodeStep(model, sources, kernel)
        except ValueError as e:  # a shape the C kernel does not take: torch's int4 kernel decodes
            if kernel is None:
                raise
            step, why_no_kernel = DecodeStep(model, sources), f"{kernel.description}: {e}"
        return DecodeWeights(
            packed_linears=len(sources),
            dense_linears=0,
            bytes_per_token=step.nbytes + head.bytes_per_token,
            added_bytes=step.nbytes + head.added_bytes,
            source=source_kind,
            head=head,
            step=step,
            recheck_margin=KERNEL_RECHECK_MARGIN if step.kernel is not None else RECHECK_MARGIN,
            why_no_kernel=why_no_kernel,
        )
    packed = dense = 0
    bytes_per_token = added = 0
    for name, linear in linears:
        if name not in sources:
            dense += 1
            bytes_per_token += linear.weight.numel() * linear.weight.element_size()
            continue
        module = PackedLinear(linear, sources[name])
        model.set_submodule(name, module)
        packed += 1
        bytes_per_token += module.packed_bytes
        added += module.packed_bytes
    return DecodeWeights(
        packed_linears=packed,
        dense_linears=dense,
        bytes_per_token=bytes_per_token + head.bytes_per_token,
        added_bytes=added + head.added_bytes,
        source=source_kind,
        head=head,
        why_not_fused=why_not,
    )
