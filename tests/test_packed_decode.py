"""The 4-bit decode path (model/lm/packed.py, model/lm/gguf_blocks.py) against the fp32 path: the
kernel's zero-point convention, Q4_1 held exactly by the int4pack form, prefill and gradients on the
dense weights, logits / greedy tokens / attention rows on a tiny model and on SmolLM2, the GGUF's own
integers read and cached, ``--llm DIR`` quantized at load, and the ``--no-packed`` switch."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from gguf import GGMLQuantizationType, GGUFWriter
from gguf.quants import dequantize, quantize
from transformers import PreTrainedModel, Qwen2Config, Qwen2ForCausalLM
from transformers.modeling_gguf_pytorch_utils import LlamaTensorProcessor

from model.lm.bevlm import BEVLM_ATTENTION, AttentionCapture, BevLM, BevLmConfig, answer_cache
from model.lm.gguf_blocks import q4_1_linears
from model.lm.llm import HfDirSpec, SmolLM2Spec, TinySpec, build_tiny_tokenizer, load_llm
from model.lm.packed import (
    DECODE_MAX_TOKENS,
    FUSED_LINEARS,
    GROUP_SIZE,
    HEAD_CANDIDATES,
    DecodeHead,
    DecodeStep,
    Int4Groups,
    PackedLinear,
    PackedMatrix,
    at_most_threads,
    pack_for_decode,
)
from model.lm.projector import ProjectorConfig
from model.lm.q4_kernel import Q4Matrix

REPO = Path(__file__).resolve().parents[1]
C, BEV_HW, GRID = 8, (8, 8), (4, 4)
QUESTIONS = (
    "Are there moving cars to the front left of the ego car?",
    "What is the future state of the car?",
    "Predict the behavior of the ego vehicle.",
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One thread, as tests/test_lm.py: the tiny model gains nothing from two, and a busy machine slows
    two-thread decoding several times."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def int4pack_mm(x: torch.Tensor, groups: Int4Groups, dtype: torch.dtype) -> torch.Tensor:
    """The kernel on its own: (M, K) x -> (M, N), scales and zeros in ``dtype``, zero = min + 8 scale."""
    packed = torch.ops.aten._convert_weight_to_int4pack_for_cpu(groups.q.to(torch.int32), 2)
    zero = groups.minimum + 8 * groups.scale
    scales_and_zeros = torch.stack([groups.scale.t(), zero.t()], dim=-1).to(dtype).contiguous()
    return torch.ops.aten._weight_int4pack_mm_for_cpu(x.to(dtype), packed, GROUP_SIZE, scales_and_zeros)


def q4_1_like(N: int, K: int, seed: int = 0) -> Int4Groups:
    """Random groups with fp16 scales and minimums, as a Q4_1 block stores them."""
    g = torch.Generator().manual_seed(seed)
    scale = (torch.rand(N, K // GROUP_SIZE, generator=g) * 0.02 + 1e-3).half().float()
    minimum = (-8 * scale + torch.randn(N, K // GROUP_SIZE, generator=g) * 1e-3).half().float()
    q = torch.randint(0, 16, (N, K), generator=g, dtype=torch.uint8)
    return Int4Groups(q=q, scale=scale, minimum=minimum)


# ---------------------------------------------------------------------------------------------
# The kernel and the form


def test_kernel_zero_point_convention_is_q_minus_8():
    """Multiplying the identity reads the weights back: w = (q - 8) * scale + zero, not q * scale + zero."""
    N, K = 32, 64
    g = torch.Generator().manual_seed(0)
    q = torch.randint(0, 16, (N, K), generator=g, dtype=torch.int32)
    scale, zero = torch.rand(K // GROUP_SIZE, N, generator=g), torch.randn(K // GROUP_SIZE, N, generator=g)
    packed = torch.ops.aten._convert_weight_to_int4pack_for_cpu(q, 2)
    weights_t = torch.ops.aten._weight_int4pack_mm_for_cpu(
        torch.eye(K), packed, GROUP_SIZE, torch.stack([scale, zero], -1)
    )  # (K, N) = W^T
    s, z = scale.repeat_interleave(GROUP_SIZE, 0), zero.repeat_interleave(GROUP_SIZE, 0)  # (K, N)
    torch.testing.assert_close(weights_t, (q.t() - 8) * s + z, rtol=0, atol=1e-6)
    assert (weights_t - (q.t() * s + z)).abs().max() > 0.1


def test_int4pack_holds_q4_1_exactly_with_fp32_scales_and_close_in_bf16():
    groups = q4_1_like(64, 128)
    reference = groups.dequantize()  # (N, K), as GGUF dequantizes: d * q + m in float32
    K = reference.shape[1]
    assert torch.equal(int4pack_mm(torch.eye(K), groups, torch.float32).t(), reference)
    # bf16 scales, zeros and output (the vectorized kernel's): close, not exact.
    in_bf16 = int4pack_mm(torch.eye(K), groups, torch.bfloat16).t().float()
    assert 0 < (in_bf16 - reference).abs().max() <= 0.01 * reference.abs().max()


def test_quantize_round_trips_within_half_a_step():
    weight = torch.randn(48, 96)
    weight[0, :GROUP_SIZE] = 0.25  # a constant group has no step and comes back exactly
    groups = Int4Groups.quantize(weight)
    error = (groups.dequantize() - weight).abs().reshape(48, -1, GROUP_SIZE)
    assert bool((error <= groups.scale[..., None] / 2 + 1e-6).all())
    assert torch.equal(groups.dequantize()[0, :GROUP_SIZE], weight[0, :GROUP_SIZE])


def test_packed_linear_uses_the_kernel_for_few_tokens_and_the_dense_weight_otherwise():
    torch.manual_seed(0)
    dense = torch.nn.Linear(64, 48, bias=True).requires_grad_(False)
    groups = q4_1_like(48, 64)
    dense.weight.copy_(groups.dequantize())
    packed = PackedLinear(dense, groups)
    assert set(packed.state_dict()) == {"weight", "bias"}  # the packed buffers never reach a checkpoint
    few = torch.randn(1, DECODE_MAX_TOKENS, 64)
    torch.testing.assert_close(packed(few), dense(few), rtol=2e-2, atol=2e-2 * dense(few).abs().max())
    assert not torch.equal(packed(few), dense(few))  # bf16: close, not exact
    many = torch.randn(1, DECODE_MAX_TOKENS + 1, 64)
    assert torch.equal(packed(many), dense(many))
    x = few.clone().requires_grad_(True)  # a gradient to carry: the dense weights, whatever the length
    packed(x).sum().backward()
    assert torch.equal(x.grad, dense.weight.sum(0).expand_as(x))
    with pytest.raises(ValueError, match="cannot pack"):
        PackedLinear(torch.nn.Linear(40, 48), q4_1_like(48, 64))


def test_decode_head_picks_the_fp32_heads_token_and_gives_its_values():
    g = torch.Generator().manual_seed(0)
    weight = torch.randn(4096, 96, generator=g) * 0.1
    head = DecodeHead(weight)
    for seed in range(20):
        hidden = torch.randn(96, generator=torch.Generator().manual_seed(seed)) * 8
        masked = [int(torch.argmax(weight @ hidden))] if seed % 2 else []  # the best one banned: the next
        full = weight @ hidden
        full[masked] = float("-inf")
        logits = head.logits(hidden, masked)
        assert int(logits.argmax()) == int(full.argmax())
        top = full.topk(HEAD_CANDIDATES // 2).indices  # the likeliest carry the fp32 head's values
        torch.testing.assert_close(logits[top], full[top], rtol=1e-5, atol=1e-5)
        assert torch.isinf(logits[masked]).all() if masked else True
        finite = torch.isfinite(full)
        assert (logits - full)[finite].abs().max() < 0.01 * full[finite].abs().max()  # the int8 read
    assert head.steps == 20 and head.fallbacks == 0


def test_decode_head_bounds_hold_for_every_token():
    # Heavy-tailed rows (a few large weights set a row's int8 step) and hidden states with outlier
    # dimensions, as LLMs have: every token's fp32 logit stays at or below the int8 read's upper bound.
    g = torch.Generator().manual_seed(4)
    weight = torch.randn(2048, 96, generator=g) * 0.05
    weight[::7, 3] = 2.0
    weight[::11] *= 30
    head = DecodeHead(weight)
    for seed in range(10):
        hidden = torch.randn(96, generator=torch.Generator().manual_seed(seed)) * 4
        hidden[seed] = 80.0
        approx, upper = head.read(hidden)
        exact = weight @ hidden
        assert (exact <= upper).all()
        assert (approx <= upper).all()


def test_decode_head_falls_back_to_fp32_when_the_bound_cannot_decide():
    # Logits that differ by less than bf16 can tell apart: the bound cannot rule out the tokens outside
    # the candidates, so the step runs the fp32 head and still picks its token.
    base = torch.randn(96, generator=torch.Generator().manual_seed(1))
    weight = base.expand(4096, 96) + torch.randn(4096, 96, generator=torch.Generator().manual_seed(2)) * 1e-5
    head = DecodeHead(weight)
    hidden = torch.randn(96, generator=torch.Generator().manual_seed(3))
    logits = head.logits(hidden, [])
    assert head.fallbacks == 1
    assert torch.equal(logits, weight @ hidden)


# ---------------------------------------------------------------------------------------------
# A tiny model, packed and not


def kernel_weights(matrix: PackedMatrix | Q4Matrix, sizes: list[int]) -> list[torch.Tensor]:
    """The (N, K) weights the kernel computes with (torch's int4: bf16 scales and zeros; the C kernel:
    Q4_1's float16 ones), split into the stacked parts."""
    if isinstance(matrix, Q4Matrix):
        return list(matrix.dequantize().split(sizes))
    K = matrix.packed.shape[1] * 2
    weights_t = torch.ops.aten._weight_int4pack_mm_for_cpu(
        torch.eye(K), matrix.packed, GROUP_SIZE, matrix.scales_and_zeros.float()
    )  # (K, N)
    return list(weights_t.t().split(sizes))


def step_weights(step: DecodeStep, model) -> dict[str, torch.Tensor]:
    """Module name -> the weight the fused step decodes with, for every linear it holds."""
    out = {}
    for i, (layer, module) in enumerate(zip(step.layers, model.model.layers, strict=True)):
        for matrix, names in (
            (layer.qkv, FUSED_LINEARS[:3]),
            (layer.o, FUSED_LINEARS[3:4]),
            (layer.gate_up, FUSED_LINEARS[4:6]),
            (layer.down, FUSED_LINEARS[6:]),
        ):
            sizes = [module.get_submodule(n).out_features for n in names]
            for name, weight in zip(names, kernel_weights(matrix, sizes), strict=True):
                out[f"model.layers.{i}.{name}"] = weight
    return out


@pytest.fixture(scope="module")
def tiny_pair() -> tuple[BevLM, BevLM]:
    """(packed, fp32) BevLMs on the same tiny LLM weights and the same projector."""
    packed, fp32 = load_llm(TinySpec(packed=True)), load_llm(TinySpec())
    assert packed.content_hash == fp32.content_hash and packed.name == fp32.name
    assert packed.decode is not None and fp32.decode is None
    assert packed.decode.packed_linears == 2 * 7 and packed.decode.source == "quantized"
    assert packed.decode.step is not None  # a Llama: the fused step decodes
    config = BevLmConfig(bev_channels=C, bev_hw=BEV_HW, projector=ProjectorConfig(token_grid=GRID))
    torch.manual_seed(0)
    model_packed = BevLM(None, packed, config)
    torch.manual_seed(0)
    model_fp32 = BevLM(None, fp32, config)
    # The tiny model's weights are not 4-bit values: give both models' dense weights the packed form's,
    # so that the two differ by the kernel alone (bf16 activations and scales), as SmolLM2's do.
    for name, weight in step_weights(packed.decode.step, packed.model).items():
        packed.model.get_submodule(name).weight.copy_(weight)
        fp32.model.get_submodule(name).weight.copy_(weight)
    return model_packed, model_fp32


def bev_tokens(model: BevLM, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        return model.tokens(torch.randn(1, C, *BEV_HW, generator=g)) * 20.0


def test_tiny_prefill_is_the_fp32_path_exactly(tiny_pair):
    packed, fp32 = tiny_pair
    tokens = bev_tokens(packed, 1)
    a, b = packed.prefill(tokens), fp32.prefill(tokens)
    assert a.length == b.length > DECODE_MAX_TOKENS
    for (ka, va), (kb, vb) in zip(a.layers, b.layers, strict=True):
        assert torch.equal(ka, kb) and torch.equal(va, vb)


def test_tiny_decode_logits_close_and_greedy_tokens_and_attention_equal(tiny_pair):
    packed, fp32 = tiny_pair
    for seed, question in enumerate(QUESTIONS, start=1):
        tokens = bev_tokens(packed, seed)
        prefix_a, prefix_b = packed.prefill(tokens), fp32.prefill(tokens)
        a = packed.answer(prefix_a, question, max_new_tokens=8, min_new_tokens=8)
        b = fp32.answer(prefix_b, question, max_new_tokens=8, min_new_tokens=8)
        assert a.token_ids == b.token_ids
        torch.testing.assert_close(a.attention, b.attention, rtol=0, atol=2e-2)
        assert a.logprob == pytest.approx(b.logprob, abs=0.05 * len(a.token_ids))
    # One fused step's logits against the fp32 model's on the same prompt cache.
    step = packed._decode_step
    ids = torch.tensor([packed.question_ids(QUESTIONS[0])])
    with torch.no_grad():
        cache_a, cache_b = answer_cache(packed.llm.config, 4), answer_cache(fp32.llm.config, 4)
        packed.llm.model(input_ids=ids, cache=cache_a, use_cache=True)
        fp32.llm.model(input_ids=ids, cache=cache_b, use_cache=True)
        x = packed.llm.get_input_embeddings()(torch.tensor([[7]]))
        position = ids.shape[1]
        hidden_a, _ = step(x[0], position, cache_a)
        logits_a = packed.llm.lm_head(hidden_a)[0]
        position_ids = torch.tensor([[position]])
        logits_b = fp32.llm(inputs_embeds=x, position_ids=position_ids, cache=cache_b).logits[0, -1]
    assert (logits_a - logits_b).abs().max() <= 0.02 * logits_b.abs().max()
    assert int(logits_a.argmax()) == int(logits_b.argmax())


def test_near_ties_are_decided_again_on_the_fp32_weights(tiny_pair):
    """A margin no step clears redoes every step on the fp32 weights: the fp32 path's answers exactly.
    A margin of 0 redoes none."""
    packed, fp32 = tiny_pair
    llm = packed.llm_info
    head = llm.decode.head

    def with_margin(margin: float) -> BevLM:
        torch.manual_seed(0)  # the fixture's projector and markers
        return BevLM(None, replace(llm, decode=replace(llm.decode, recheck_margin=margin)), packed.config)

    always, never = with_margin(math.inf), with_margin(0.0)
    for seed, question in enumerate(QUESTIONS, start=1):
        tokens = bev_tokens(packed, seed)
        reference = fp32.answer(fp32.prefill(tokens), question, max_new_tokens=8, min_new_tokens=8)
        before = head.rechecks
        a = always.answer(always.prefill(tokens), question, max_new_tokens=8, min_new_tokens=8)
        # Every step; the question's own tokens too where the step takes several (the C kernel's).
        assert head.rechecks - before == len(a.token_ids) - (0 if llm.decode.step.takes_many else 1)
        assert a.token_ids == reference.token_ids
        torch.testing.assert_close(a.attention, reference.attention, rtol=0, atol=1e-6)
        before = head.rechecks
        never.answer(never.prefill(tokens), question, max_new_tokens=8, min_new_tokens=8)
        assert head.rechecks == before


def tiny_llama() -> PreTrainedModel:
    return load_llm(TinySpec()).model


def tiny_qwen2() -> PreTrainedModel:
    """A two-layer Qwen2 (the family of the usual ``--llm DIR`` choices): q, k and v carry biases."""
    config = Qwen2Config(
        vocab_size=128,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        attn_implementation="sdpa",
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = Qwen2ForCausalLM(config)
        for layer in model.model.layers:  # HF starts them at zero: values, so the stacked bias shows
            for name in FUSED_LINEARS[:3]:
                layer.get_submodule(name).bias.data.normal_()
    return model.eval().requires_grad_(False)


@pytest.mark.parametrize("build", [tiny_llama, tiny_qwen2], ids=["llama", "qwen2"])
def test_fused_step_computes_what_the_per_layer_packed_path_computes(build):
    """The fused step (q/k/v and gate/up stacked, HF's modules bypassed) against the PackedLinear path on
    the same 4-bit weights: the same hidden state and the same attention rows, to float32 rounding."""
    fused, per_layer = build(), build()
    decode_fused = pack_for_decode(fused)
    decode_per_layer = pack_for_decode(per_layer, fused=False)
    assert decode_fused.step is not None and decode_per_layer.step is None
    assert decode_per_layer.why_not_fused == "not asked for (fused=False)"
    assert decode_fused.bytes_per_token == decode_per_layer.bytes_per_token
    assert isinstance(per_layer.get_submodule("model.layers.0.mlp.up_proj"), PackedLinear)
    assert isinstance(fused.get_submodule("model.layers.0.mlp.up_proj"), torch.nn.Linear)
    per_layer.set_attn_implementation(BEVLM_ATTENTION)  # BevLM's: sdpa with the attention capture
    config = fused.config
    ids = torch.tensor([[5, 17, 33, 40, 41, 42, 43, 44, 45, 46, 47, 48]])  # more than DECODE_MAX_TOKENS
    with torch.no_grad():
        cache_a, cache_b = answer_cache(config, 8), answer_cache(config, 8)
        fused.model(input_ids=ids, cache=cache_a, use_cache=True)
        per_layer.model(input_ids=ids, cache=cache_b, use_cache=True)
        for position, token in enumerate((7, 99, 3), start=ids.shape[1]):
            x = fused.get_input_embeddings()(torch.tensor([[token]]))
            hidden, rows = decode_fused.step(x[0], position, cache_a, slice(2, 9))
            capture = AttentionCapture(config.num_hidden_layers, slice(2, 9))
            reference = per_layer.model(
                inputs_embeds=x,
                position_ids=torch.tensor([[position]]),
                cache=cache_b,
                use_cache=True,
                bev_capture=capture,
            )
            torch.testing.assert_close(hidden, reference.last_hidden_state[0], rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(torch.stack(rows, 1), capture.stacked(), rtol=1e-5, atol=1e-6)


def test_a_model_the_fused_step_does_not_know_decodes_per_layer():
    llm = load_llm(TinySpec())
    llm.model.config.hidden_act = "gelu"  # the fused step computes SiLU gating only
    decode = pack_for_decode(llm.model)
    assert decode.step is None and "activation 'gelu'" in decode.why_not_fused
    assert decode.packed_linears == 14
    assert isinstance(llm.model.get_submodule("model.layers.1.self_attn.q_proj"), PackedLinear)
    with pytest.raises(ValueError, match="no fused decode step"):
        DecodeStep(llm.model, {})


def test_tiny_scores_and_gradients_run_on_the_dense_weights(tiny_pair):
    packed, fp32 = tiny_pair
    tokens = bev_tokens(packed, 1)
    answer = fp32.answer(fp32.prefill(tokens), QUESTIONS[0], max_new_tokens=4)
    grads = []
    for model in tiny_pair:
        x = tokens.clone().requires_grad_(True)
        scored = model.score_answer(x, QUESTIONS[0], answer.token_ids, output_attentions=True)
        scored.logprobs.sum().backward()
        grads.append((scored.logprobs.detach(), x.grad, scored.attentions))
    (lp_a, grad_a, att_a), (lp_b, grad_b, att_b) = grads
    assert torch.equal(lp_a, lp_b) and torch.equal(grad_a, grad_b)
    assert all(torch.equal(x, y) for x, y in zip(att_a, att_b, strict=True))


def test_pack_refuses_4bit_values_that_do_not_reproduce_the_weights():
    llm = load_llm(TinySpec())
    name = "model.layers.0.self_attn.q_proj"
    weight = llm.model.get_submodule(name).weight
    with pytest.raises(ValueError, match="do not reproduce"):
        pack_for_decode(llm.model, {name: Int4Groups.quantize(weight)})  # rounded: not the same weight


def test_hf_directory_in_bf16_is_quantized_at_load(tmp_path):
    model_dir = tmp_path / "tiny-bf16"
    source = load_llm(TinySpec())
    source.model.to(torch.bfloat16).save_pretrained(model_dir)
    build_tiny_tokenizer().save_pretrained(model_dir)
    packed = load_llm(HfDirSpec(model_dir, cache_dir=tmp_path / "cache", packed=True))
    fp32 = load_llm(HfDirSpec(model_dir, cache_dir=tmp_path / "cache"))
    assert packed.decode is not None and packed.decode.source == "quantized"
    assert packed.decode.packed_linears == 14 and packed.content_hash == fp32.content_hash
    # The packed model decodes what it holds, the 4-bit rounding of each weight (within half a step,
    # see above): an fp32 model given those rounded weights answers alike, up to bf16.
    assert packed.decode.step is not None
    for name, weight in step_weights(packed.decode.step, packed.model).items():
        module = fp32.model.get_submodule(name)
        assert (weight - Int4Groups.quantize(module.weight).dequantize()).abs().max() < 0.01
        module.weight.copy_(weight)
        packed.model.get_submodule(name).weight.copy_(weight)  # the prompt pass too: only the kernel differs
    config = fp32.model.config
    ids = torch.tensor([[5, 17, 33]])
    with torch.no_grad():
        cache_a, cache_b = answer_cache(config, 4), answer_cache(config, 4)
        packed.model.model(input_ids=ids, cache=cache_a, use_cache=True)
        fp32.model.model(input_ids=ids, cache=cache_b, use_cache=True)
        x = fp32.model.get_input_embeddings()(torch.tensor([[9]]))
        hidden_a, _ = packed.decode.step(x[0], 3, cache_a)
        logits_a = packed.model.lm_head(hidden_a)[0]
        logits_b = fp32.model(inputs_embeds=x, position_ids=torch.tensor([[3]]), cache=cache_b).logits[0, -1]
    assert (logits_a - logits_b).abs().max() <= 0.02 * logits_b.abs().max()
    assert int(logits_a.argmax()) == int(logits_b.argmax())


# ---------------------------------------------------------------------------------------------
# GGUF Q4_1 blocks


def test_q4_1_blocks_read_from_a_gguf_in_transformers_row_order_and_cached(tmp_path):
    """A llama GGUF with Q4_1 q/k/v projections: the 4-bit groups dequantize to exactly what gguf's own
    dequantization and transformers' q/k row permutation give; the second read comes from the cache."""
    heads, kv_heads, hidden = 4, 2, 64
    shapes = {"attn_q": (hidden, hidden), "attn_k": (32, hidden), "attn_v": (32, hidden)}
    rng = np.random.default_rng(0)
    path = tmp_path / "tiny.gguf"
    writer = GGUFWriter(str(path), "llama")
    expected = {}
    for kind, (n, k) in shapes.items():
        raw = quantize(rng.standard_normal((n, k)).astype(np.float32), GGMLQuantizationType.Q4_1)
        writer.add_tensor(f"blk.0.{kind}.weight", raw, raw_dtype=GGMLQuantizationType.Q4_1)
        processor = LlamaTensorProcessor(
            config={"num_attention_heads": heads, "num_key_value_heads": kv_heads}
        )
        weights = processor.process(
            dequantize(raw, GGMLQuantizationType.Q4_1), f"blk.0.{kind}.weight"
        ).weights
        expected[kind] = torch.from_numpy(np.ascontiguousarray(weights))
    writer.add_tensor("blk.0.attn_norm.weight", np.ones(hidden, dtype=np.float32))  # not Q4_1: left out
    writer.write_header_to_file()
    writer.write_kv_data_to_file()
    writer.write_tensors_to_file()
    writer.close()

    cache = tmp_path / "q4_1.safetensors"
    groups = q4_1_linears(path, cache, heads, kv_heads)
    modules = {"attn_q": "self_attn.q_proj", "attn_k": "self_attn.k_proj", "attn_v": "self_attn.v_proj"}
    assert set(groups) == {f"model.layers.0.{m}" for m in modules.values()}
    for kind, module in modules.items():
        assert torch.equal(groups[f"model.layers.0.{module}"].dequantize(), expected[kind])
    path.unlink()  # the cache alone now
    again = q4_1_linears(path, cache, heads, kv_heads)
    assert all(
        torch.equal(again[n].q, g.q) and torch.equal(again[n].scale, g.scale) for n, g in groups.items()
    )


# ---------------------------------------------------------------------------------------------
# SmolLM2 and the command line


@pytest.mark.slow
def test_smollm2_packed_from_the_gguf_integers_against_fp32():
    """Every decoder linear packed from the file's own Q4_1 integers (pack_for_decode checks each one
    reproduces the dequantized fp32 weight bit for bit), then the answer of tests/test_lm.py on both."""
    packed, fp32 = load_llm(SmolLM2Spec(packed=True)), load_llm(SmolLM2Spec())
    assert packed.decode is not None and packed.decode.source == "gguf"
    assert packed.decode.packed_linears == 30 * 7 and packed.decode.dense_linears == 0
    assert packed.decode.step is not None  # SmolLM2 is a Llama: the fused step decodes it
    config = BevLmConfig(bev_channels=32, bev_hw=(10, 10), projector=ProjectorConfig(token_grid=(10, 10)))
    torch.manual_seed(0)
    model_packed = BevLM(None, packed, config)
    torch.manual_seed(0)
    model_fp32 = BevLM(None, fp32, config)
    with torch.no_grad():
        tokens = model_packed.tokens(torch.randn(1, 32, 10, 10))
    question = "What is the capital of France?"
    a = model_packed.answer(model_packed.prefill(tokens), question, max_new_tokens=12)
    b = model_fp32.answer(model_fp32.prefill(tokens), question, max_new_tokens=12)
    assert a.token_ids == b.token_ids and "Paris" in a.text
    torch.testing.assert_close(a.attention, b.attention, rtol=0, atol=2e-2)
    ids = torch.tensor([model_packed.prefix_ids[:4]])
    with torch.no_grad():
        logits_a, logits_b = (
            packed.model(input_ids=ids).logits[0, -1],
            fp32.model(input_ids=ids).logits[0, -1],
        )
    assert (logits_a - logits_b).abs().max() <= 0.02 * logits_b.abs().max()
    assert int(logits_a.argmax()) == int(logits_b.argmax())


def test_serve_decodes_packed_unless_told_not_to():
    sys.path.insert(0, str(REPO))
    import serve

    assert serve.parse_args([]).packed
    assert not serve.parse_args(["--no-packed"]).packed


def test_bench_names_why_llamacpp_was_not_measured(tmp_path):
    sys.path.insert(0, str(REPO / "bench"))
    from qa_latency import llamacpp_figures

    missing = llamacpp_figures(tmp_path / "no-python", threads=2, repeats=1)
    assert missing["llamacpp_tokens_per_s"] is None and "setup_llamacpp.sh" in missing["llamacpp_reason"]
    without = llamacpp_figures(Path(sys.executable), threads=2, repeats=1)  # the suite's venv has none
    assert without["llamacpp_tokens_per_s"] is None and "does not import" in without["llamacpp_reason"]


def test_bench_runs_llamacpp_with_the_callers_wait_policy_not_its_own(tmp_path, monkeypatch):
    # The bench sets OMP_WAIT_POLICY=PASSIVE for torch; llama.cpp is OpenMP too and must not inherit it.
    sys.path.insert(0, str(REPO / "bench"))
    import qa_latency

    fake = tmp_path / "python"  # stands in for .venv-llamacpp's python: records the policy it was given
    fake.write_text(
        "#!/usr/bin/env bash\n"
        '[ "$1" = -c ] && exit 0\n'
        'while [ $# -gt 0 ]; do [ "$1" = --json-out ] && out=$2; shift; done\n'
        'echo "{\\"llamacpp_tokens_per_s\\": 1.0, \\"seen\\": \\"${OMP_WAIT_POLICY-unset}\\"}" > "$out"\n'
    )
    fake.chmod(0o755)
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    monkeypatch.setattr(qa_latency, "CALLER_OMP_WAIT_POLICY", None)
    unset = qa_latency.llamacpp_figures(fake, threads=2, repeats=1)
    assert unset["seen"] == "unset" and unset["llamacpp_reason"] is None
    assert unset["llamacpp_omp_wait_policy"].startswith("unset")
    monkeypatch.setattr(qa_latency, "CALLER_OMP_WAIT_POLICY", "ACTIVE")
    given = qa_latency.llamacpp_figures(fake, threads=2, repeats=1)
    assert given["seen"] == "ACTIVE" and given["llamacpp_omp_wait_policy"] == "ACTIVE"


def test_at_most_threads_lowers_and_restores_but_never_raises():
    before = torch.get_num_threads()  # 1: the module's fixture
    torch.set_num_threads(2)
    try:
        with at_most_threads(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with pytest.raises(RuntimeError), at_most_threads(1):
            raise RuntimeError("a failing step")
        assert torch.get_num_threads() == 2
        with at_most_threads(4):
            assert torch.get_num_threads() == 2
        with at_most_threads(None):
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_fused_steps_run_on_the_decode_threads_and_answer_as_on_the_callers(tiny_pair):
    """A caller on two threads: every fused step (with the C kernel the question's tokens too) runs on
    ``DecodeWeights.threads`` (one), and the answer is the one decoded on the caller's two threads
    throughout."""
    packed, _ = tiny_pair
    llm = packed.llm_info
    seen: list[int] = []
    step = llm.decode.step

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return step(*args, **kwargs)

    spy.takes_many = step.takes_many

    def with_threads(threads: int | None) -> BevLM:
        torch.manual_seed(0)  # the fixture's projector and markers
        model = BevLM(None, replace(llm, decode=replace(llm.decode, threads=threads)), packed.config)
        model._decode_step = spy
        return model

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        one, callers = with_threads(1), with_threads(None)
        tokens = bev_tokens(packed, 1)
        a = one.answer(one.prefill(tokens), QUESTIONS[0], max_new_tokens=6, min_new_tokens=6)
        assert seen and set(seen) == {1}
        assert torch.get_num_threads() == 2
        seen.clear()
        b = callers.answer(callers.prefill(tokens), QUESTIONS[0], max_new_tokens=6, min_new_tokens=6)
        assert seen and set(seen) == {2}
        assert a.token_ids == b.token_ids
        torch.testing.assert_close(a.attention, b.attention, rtol=0, atol=1e-6)
    finally:
        torch.set_num_threads(before)


def test_decode_kernels_bench_times_every_form(tmp_path):
    """bench/decode_kernels.py runs each weight form and attention call and prints their times as JSON,
    the fused step's own int4 form and bmm among them."""
    run = subprocess.run(
        [sys.executable, str(REPO / "bench" / "decode_kernels.py"), "--repeats", "1"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    linears, attention = out["linears_ms_per_step"], out["attention_ms_per_step"]
    assert {"fp32", "q4_kernel (default)", "int4pack (torch, without a C compiler)"} <= set(linears)
    assert {"bmm (default)", "sdpa_gqa"} <= set(attention)
    assert all(ms > 0 for ms in [*linears.values(), *attention.values()])
    assert out["threads"] == 1
