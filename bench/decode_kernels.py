"""CPU kernels for one decoded token, side by side: SmolLM2-135M's 120 decoder-layer linear calls of a
fused step (q/k/v and gate/up stacked, as ``model.lm.packed.DecodeStep`` holds them) at one token, in
the C kernel's form and each weight form torch can multiply on a CPU, and the step's attention over a
660-key cache in each way torch can compute it; prints one JSON object of milliseconds per step
(medians).

    python bench/decode_kernels.py [--threads 1] [--repeats 15]

Random weights and inputs of SmolLM2's shapes: the time depends on the shapes and the form, not the
values. What it answers is whether another weight form or attention call would make the step faster
than the C kernel the fused step uses (``model/lm/q4_kernel.c``, which does the step's attention
itself too) or torch's int4 kernel and two ``bmm``s, which it uses without a C compiler. Every form
reads its own copy of the weights, in turn, so each timing streams its weights from memory as decoding
does.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # the server's and the other benches' setting

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from torch import nn  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from model.lm.llm import default_cache_dir  # noqa: E402
from model.lm.packed import Int4Groups, PackedMatrix  # noqa: E402
from model.lm.q4_kernel import KernelUnavailable, Q4Matrix, load_q4_kernel  # noqa: E402

LAYERS = 30
# (N, K) of the stacked qkv, o, stacked gate/up and down of one SmolLM2-135M layer.
SHAPES = ((960, 576), (576, 576), (3072, 576), (576, 1536))
KV_HEADS, GROUP, HEAD_DIM, KEYS, CAPACITY = 3, 3, 64, 660, 700  # 625 BEV tokens and the prompt


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def _linear(weight: torch.Tensor) -> nn.Linear:
    linear = nn.Linear(weight.shape[1], weight.shape[0], bias=False)
    linear.weight.data = weight
    return linear


def linear_forms(weights: list[torch.Tensor]) -> dict[str, Callable[[], object]]:
    """One step's 120 one-token products in each form; each closure runs all of them."""
    xs = {k: torch.randn(1, k) for _, k in SHAPES}

    def run(calls: list[Callable[[torch.Tensor], object]], ks: list[int], cast=lambda x: x):
        inputs = [cast(xs[k]) for k in ks]
        return lambda: [call(x) for call, x in zip(calls, inputs, strict=True)]

    ks = [w.shape[1] for w in weights]
    forms: dict[str, Callable[[], object]] = {}
    forms["fp32"] = run([lambda x, w=w: F.linear(x, w) for w in weights], ks)
    bf16 = [w.bfloat16() for w in weights]
    forms["bf16_dense"] = run([lambda x, w=w: F.linear(x, w) for w in bf16], ks, lambda x: x.bfloat16())
    groups = [Int4Groups.quantize(w) for w in weights]
    packed = [PackedMatrix.of([_linear(w)], [g]) for w, g in zip(weights, groups, strict=True)]
    forms["int4pack (torch, without a C compiler)"] = run(packed, ks)
    try:  # the default fused step's kernel (model/lm/q4_kernel.c), one product a call here
        kernel = load_q4_kernel(default_cache_dir() / "kernels")
        q4 = [Q4Matrix(kernel, g.q, g.scale, g.minimum) for g in groups]
        forms["q4_kernel (default)"] = run([lambda x, m=m: m(x[0]) for m in q4], ks)
    except KernelUnavailable:
        pass
    rows = []  # per-row int8: (q (N, K) int8, scale (N,) float32)
    for w in weights:
        scale = w.abs().amax(1) / 127
        rows.append(((w / scale[:, None]).round().to(torch.int8), scale))
    scales_bf16 = [s.bfloat16() for _, s in rows]
    forms["int8_weight_only"] = run(
        [
            lambda x, q=q, s=s: torch.ops.aten._weight_int8pack_mm(x, q, s)
            for (q, _), s in zip(rows, scales_bf16, strict=True)
        ],
        ks,
        lambda x: x.bfloat16(),
    )
    transposed = [q.t().contiguous() for q, _ in rows]
    forms["int_mm_int8"] = run(
        [lambda x, q=q: torch._int_mm(x, q) for q in transposed], ks, lambda x: x.round().to(torch.int8)
    )
    for engine in ("fbgemm", "x86", "onednn"):
        if engine not in torch.backends.quantized.supported_engines:
            continue
        torch.backends.quantized.engine = engine
        prepacked = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # quantize_per_channel's deprecation notice
            for (_, s), w in zip(rows, weights, strict=True):
                zero = torch.zeros(w.shape[0], dtype=torch.long)
                qw = torch.quantize_per_channel(w, s.double(), zero, 0, torch.qint8)
                prepacked.append(torch.ops.quantized.linear_prepack(qw, None))
        forms[f"dynamic_int8_{engine}"] = run(
            [lambda x, p=p: torch.ops.quantized.linear_dynamic(x, p, True) for p in prepacked], ks
        )
    if "fbgemm" in torch.backends.quantized.supported_engines:
        torch.backends.quantized.engine = "fbgemm"
        fp16 = [torch.ops.quantized.linear_prepack_fp16(w, None) for w in weights]
        forms["fp16_fbgemm"] = run(
            [lambda x, p=p: torch.ops.quantized.linear_dynamic_fp16(x, p) for p in fp16], ks
        )
    return forms


def attention_forms() -> dict[str, Callable[[], object]]:
    """One step's attention over every layer's cache (a view of a preallocated buffer, as
    ``PreallocatedLayer`` keeps it), in each way of computing it."""
    keys = [torch.randn(1, KV_HEADS, CAPACITY, HEAD_DIM) for _ in range(LAYERS)]
    values = [torch.randn(1, KV_HEADS, CAPACITY, HEAD_DIM) for _ in range(LAYERS)]
    q = torch.randn(KV_HEADS, GROUP, HEAD_DIM)

    def bmm_default():  # DecodeStep's on torch's int4 kernel
        for k, v in zip(keys, values, strict=True):
            weights = torch.softmax(q @ k[0, :, :KEYS].transpose(1, 2), dim=-1)
            weights @ v[0, :, :KEYS]

    def per_head_mm():
        for k, v in zip(keys, values, strict=True):
            for h in range(KV_HEADS):
                torch.mm(torch.softmax(torch.mm(q[h], k[0, h, :KEYS].t()), dim=-1), v[0, h, :KEYS])

    def einsum():
        for k, v in zip(keys, values, strict=True):
            weights = torch.softmax(torch.einsum("kgd,kld->kgl", q, k[0, :, :KEYS]), dim=-1)
            torch.einsum("kgl,kld->kgd", weights, v[0, :, :KEYS])

    keys_bf16 = [k.bfloat16() for k in keys]
    values_bf16 = [v.bfloat16() for v in values]

    def bf16_cache():
        qb = q.bfloat16()
        for k, v in zip(keys_bf16, values_bf16, strict=True):
            weights = torch.softmax((qb @ k[0, :, :KEYS].transpose(1, 2)).float(), dim=-1)
            weights.bfloat16() @ v[0, :, :KEYS]

    def sdpa_gqa():  # no attention weights to capture
        query = q.reshape(1, KV_HEADS * GROUP, 1, HEAD_DIM)
        for k, v in zip(keys, values, strict=True):
            F.scaled_dot_product_attention(query, k[..., :KEYS, :], v[..., :KEYS, :], enable_gqa=True)

    return {
        "bmm (default)": bmm_default,
        "per_head_mm": per_head_mm,
        "einsum": einsum,
        "bf16_cache": bf16_cache,
        "sdpa_gqa": sdpa_gqa,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="1: the fused step's own (DECODE_THREADS)")
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    weights = [torch.randn(n, k) * 0.05 for _ in range(LAYERS) for n, k in SHAPES]
    out = {
        "threads": args.threads,
        "omp_wait_policy": os.environ["OMP_WAIT_POLICY"],
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "repeats": args.repeats,
        "linears_ms_per_step": {k: median_ms(fn, args.repeats) for k, fn in linear_forms(weights).items()},
        "attention_ms_per_step": {k: median_ms(fn, args.repeats) for k, fn in attention_forms().items()},
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
