"""The C decode kernel (model/lm/q4_kernel.c, .py): its matrix-vector product against the float64 product
of the same Q4_1 weights within the bound its input rounding allows, the AVX-512 and portable builds
alike, a whole decoding step against the fp32 model on the same weights (hidden state, KV cache,
attention rows), the refusals, and the fallback to torch's int4 kernel where it cannot be built."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_packed_decode import tiny_llama, tiny_qwen2
from transformers import DynamicCache

from model.lm.bevlm import answer_cache
from model.lm.llm import TinySpec, default_cache_dir, load_llm
from model.lm.packed import KERNEL_RECHECK_MARGIN, DecodeStep, Int4Groups, pack_for_decode
from model.lm.q4_kernel import KernelUnavailable, Q4Kernel, Q4Matrix, load_q4_kernel

X_LIMIT = 16383  # the kernel's integer range for an input


@pytest.fixture(scope="module")
def kernel() -> Q4Kernel:
    return load_q4_kernel(default_cache_dir() / "kernels")


@pytest.fixture(scope="module")
def portable() -> Q4Kernel:
    return load_q4_kernel(default_cache_dir() / "kernels", portable=True)


def random_groups(N: int, K: int, seed: int) -> Int4Groups:
    """Q4_1 groups as a GGUF holds them: float16 scales and minimums, q in [0, 15]."""
    g = torch.Generator().manual_seed(seed)
    G = K // 32
    return Int4Groups(
        q=torch.randint(0, 16, (N, K), generator=g, dtype=torch.uint8),
        scale=(torch.rand(N, G, generator=g) * 0.02).half().float(),
        minimum=(-torch.rand(N, G, generator=g) * 0.15).half().float(),
    )


def rounding_bound(groups: Int4Groups, x: torch.Tensor) -> torch.Tensor:
    """(N,) what rounding each input to X_LIMIT steps of its group's largest value can move an output
    by: half a step times the sum of |w| over the group, summed over groups; plus float32 accumulation."""
    N, K = groups.shape
    w = groups.dequantize().double()  # (N, K)
    step = x.abs().reshape(-1, 32).amax(1).double() / X_LIMIT  # (G,)
    per_group = w.abs().reshape(N, -1, 32).sum(-1)  # (N, G)
    return (per_group * step / 2).sum(1) + 1e-5 * (w.abs() @ x.abs().double())


@pytest.mark.parametrize(
    "shape", [(64, 64), (37, 96), (576, 1536)], ids=["even", "odd-groups-tail-rows", "smollm2-down"]
)
def test_gemv_is_the_float64_product_within_its_input_rounding(kernel, portable, shape):
    N, K = shape
    groups = random_groups(N, K, seed=N)
    bias = torch.randn(N)
    x = torch.randn(K) * torch.logspace(-3, 1, K)  # inputs of very different sizes in one group
    exact = groups.dequantize().double() @ x.double() + bias.double()  # (N,)
    bound = rounding_bound(groups, x)
    for k in (kernel, portable):
        matrix = Q4Matrix(k, groups.q, groups.scale, groups.minimum, bias)
        torch.testing.assert_close(matrix.dequantize(), groups.dequantize(), rtol=0, atol=0)
        out = matrix(x)
        assert out.dtype == torch.float32 and out.shape == (N,)
        assert ((out.double() - exact).abs() <= bound).all(), (out.double() - exact).abs().max()
    a = Q4Matrix(kernel, groups.q, groups.scale, groups.minimum)(x)
    b = Q4Matrix(portable, groups.q, groups.scale, groups.minimum)(x)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)  # the same integers, summed in another order
    assert not portable.vectorized


@settings(max_examples=60, deadline=None)
@given(
    rows=st.integers(1, 41),
    groups=st.integers(1, 11),
    seed=st.integers(0, 2**16),
    magnitude=st.sampled_from([0.0, 1e-20, 1.0, 1e6]),
)
def test_gemv_on_any_shape_and_input_size_keeps_its_bound(kernel, rows, groups, seed, magnitude):
    """Every row count (the 4-row blocks and the tail), odd and even group counts, all-zero inputs and
    inputs near float32's ends of range."""
    weights = random_groups(rows, 32 * groups, seed)
    x = torch.randn(32 * groups, generator=torch.Generator().manual_seed(seed)) * magnitude
    out = Q4Matrix(kernel, weights.q, weights.scale, weights.minimum)(x)
    exact = weights.dequantize().double() @ x.double()
    assert torch.isfinite(out).all()
    assert ((out.double() - exact).abs() <= rounding_bound(weights, x) + 1e-30).all()


def test_gemv_is_far_closer_to_fp32_than_the_bf16_kernel(kernel):
    groups = random_groups(512, 576, seed=3)
    x = torch.randn(576)
    exact = groups.dequantize().double() @ x.double()
    ours = (Q4Matrix(kernel, groups.q, groups.scale, groups.minimum)(x).double() - exact).abs().max()
    from model.lm.packed import PackedMatrix

    packed = PackedMatrix.of([torch.nn.Linear(576, 512, bias=False)], [groups])
    bf16 = (packed(x[None])[0].double() - exact).abs().max()
    assert ours * 20 < bf16


def test_refusals(kernel):
    groups = random_groups(16, 64, seed=0)
    with pytest.raises(ValueError, match="whole groups"):
        Q4Matrix(kernel, groups.q[:, :48], groups.scale[:, :1], groups.minimum[:, :1])
    too_wide = random_groups(4, 32 * 2049, seed=0)
    with pytest.raises(ValueError, match="whole groups"):
        Q4Matrix(kernel, too_wide.q, too_wide.scale, too_wide.minimum)


def test_no_compiler_or_a_failing_one_says_why(tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, gcc or clang
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(KernelUnavailable, match="no C compiler"):
        load_q4_kernel(tmp_path / "k")
    failing = tmp_path / "cc"
    failing.write_text("#!/bin/sh\necho 'cc: something broke' >&2\nexit 1\n")
    failing.chmod(0o755)
    monkeypatch.setenv("CC", str(failing))
    with pytest.raises(KernelUnavailable, match="something broke"):
        load_q4_kernel(tmp_path / "k")
    assert not list((tmp_path / "k").glob("*.so")) and not list((tmp_path / "k").glob(".q4_kernel-*"))


def test_a_machine_without_the_kernel_decodes_on_torchs_int4(tmp_path, monkeypatch):
    failing = tmp_path / "cc"
    failing.write_text("#!/bin/sh\nexit 1\n")
    failing.chmod(0o755)
    monkeypatch.setenv("CC", str(failing))
    llm = load_llm(TinySpec(packed=True))
    assert llm.decode is not None and llm.decode.step is not None and llm.decode.step.kernel is None
    assert "failed on q4_kernel.c" in llm.decode.why_no_kernel
    assert llm.decode.kernel_name == "torch int4pack (bf16)"
    monkeypatch.delenv("CC")
    on = load_llm(TinySpec(packed=True))
    assert on.decode.why_no_kernel is None and on.decode.kernel_name.startswith("q4_kernel.c")
    assert on.decode.recheck_margin == KERNEL_RECHECK_MARGIN
    off = load_llm(TinySpec(packed=True, c_kernel=False))
    assert off.decode.step.kernel is None and "c_kernel=False" in off.decode.why_no_kernel


def close(a: torch.Tensor, b: torch.Tensor) -> None:
    """Within 0.1 % of the reference's largest value: each input's rounding (2^-15 of its group's
    largest) carried through two layers of a random model."""
    torch.testing.assert_close(a, b, rtol=0, atol=1e-3 * float(b.abs().max()))


@pytest.mark.parametrize("build", [tiny_llama, tiny_qwen2], ids=["llama", "qwen2"])
def test_a_kernel_step_is_the_fp32_model_on_the_same_weights(kernel, build):
    """The whole step in C against HF's fp32 modules given the 4-bit weights it holds: the hidden state,
    every layer's new key and value in the cache, and the attention rows, through a cache that has to
    grow (reserve 2, five tokens)."""
    fused, reference = build(), build()
    names = [n for n, m in fused.named_modules() if isinstance(m, torch.nn.Linear) and ".layers." in f".{n}"]
    for name in names:  # both prompt passes and the reference compute with the 4-bit weights the kernel holds
        weight = Int4Groups.quantize(reference.get_submodule(name).weight).dequantize()
        reference.get_submodule(name).weight.copy_(weight)
        fused.get_submodule(name).weight.copy_(weight)
    reference.set_attn_implementation("eager")  # for its attention rows
    decode = pack_for_decode(fused, kernel=kernel)
    assert decode.step is not None and decode.step.kernel is kernel
    config = fused.config
    ids = torch.tensor([[5, 17, 33, 40, 41, 42, 43, 44, 45, 46]])
    with torch.no_grad():
        cache_a, cache_b = answer_cache(config, 2), answer_cache(config, 2)
        fused.model(input_ids=ids, cache=cache_a, use_cache=True)
        reference.model(input_ids=ids, cache=cache_b, use_cache=True)
        capture = torch.tensor([0, 3, 4, 9])
        for position, token in enumerate((7, 99, 3, 12, 60), start=ids.shape[1]):
            x = fused.get_input_embeddings()(torch.tensor([[token]]))
            hidden, rows = decode.step(x[0], position, cache_a, capture)
            out = reference.model(
                inputs_embeds=x,
                position_ids=torch.tensor([[position]]),
                cache=cache_b,
                use_cache=True,
                output_attentions=True,
            )
            close(hidden, out.last_hidden_state[0])
            for layer_a, layer_b, attention, row in zip(
                cache_a.layers, cache_b.layers, out.attentions, rows, strict=True
            ):
                assert layer_a.length == layer_b.length == position + 1
                close(layer_a.keys, layer_b.keys)
                close(layer_a.values, layer_b.values)
                torch.testing.assert_close(row, attention[0, :, -1:, capture][:, 0][None], rtol=0, atol=1e-3)


@pytest.mark.parametrize("build", [tiny_llama, tiny_qwen2], ids=["llama", "qwen2"])
def test_several_tokens_in_one_call_are_the_same_bits_as_one_at_a_time(kernel, build):
    """A question's tokens in one call (each weight read once for all) against one call per token: the
    same last state, the same keys and values in the cache, the same attention rows of the last token."""
    model = build()
    decode = pack_for_decode(model, kernel=kernel)
    ids = torch.tensor([[5, 17, 33, 40]])
    tokens = model.get_input_embeddings()(torch.tensor([[7, 99, 3, 12, 60]]))[0]  # (5, hidden)
    capture = torch.tensor([0, 2, 3])  # keys every one of the single calls sees
    with torch.no_grad():
        caches = answer_cache(model.config, 2), answer_cache(model.config, 2)
        for cache in caches:
            model.model(input_ids=ids, cache=cache, use_cache=True)
        together, rows_together = decode.step(tokens, ids.shape[1], caches[0], capture)
        for i in range(tokens.shape[0]):
            alone, rows_alone = decode.step(tokens[i : i + 1], ids.shape[1] + i, caches[1], capture)
    assert torch.equal(together, alone) and all(map(torch.equal, rows_together, rows_alone))
    for a, b in zip(caches[0].layers, caches[1].layers, strict=True):
        assert a.length == b.length == 9 and torch.equal(a.keys, b.keys) and torch.equal(a.values, b.values)


def test_a_model_the_kernel_cannot_hold_decodes_on_torchs_int4(kernel, monkeypatch):
    import model.lm.packed as packed

    def refuse(*args, **kwargs):
        raise ValueError("K = 70000: the kernel takes whole groups of 32 up to 65536")

    monkeypatch.setattr(packed, "Q4Matrix", refuse)
    decode = pack_for_decode(tiny_llama(), kernel=kernel)
    assert decode.step is not None and decode.step.kernel is None
    assert "up to 65536" in decode.why_no_kernel and decode.kernel_name == "torch int4pack (bf16)"


def test_a_kernel_step_needs_a_preallocated_cache(kernel):
    model = tiny_llama()
    decode = pack_for_decode(model, kernel=kernel)
    x = model.get_input_embeddings()(torch.tensor([[3]]))
    with pytest.raises(TypeError, match="preallocated"):
        decode.step(x[0], 0, DynamicCache(config=model.config))
    assert isinstance(decode.step, DecodeStep)
