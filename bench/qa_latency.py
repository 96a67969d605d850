"""Question-answer latency of BEVLM with SmolLM2 on this machine: prints one JSON object.

    .venv/bin/python bench/qa_latency.py [--repeats 3] [--threads 2] [--skip-2500] [--json-out PATH]

The figures are for the default answering path, SmolLM2's linears decoded in their 4-bit form
(``model.lm.packed``). Beside them, the fp32 path (the reference, which training uses) gives
``decode_fp32_tokens_per_s`` and ``prefill_bev_625_fp32_s``, and ``answers_equal_fp32_share`` is the
share of greedy answers on a fixed set of questions over several samples that the two paths give token
for token alike; ``recheck_share`` is the share of decoding steps whose near tie (best two logits within
``recheck_margin``) was decided again on the fp32 weights, and ``answers_equal_fp32_share_no_recheck``
the agreement without that. The two paths' follow-ups and prefills are timed in turns within each repeat, so
their ratio (``decode_speedup_vs_fp32``) is measured side by side; so is torch's own int4 kernel on the
same 4-bit weights (``decode_int4pack_tokens_per_s``, ``decode_speedup_vs_int4pack``), which the default
path replaces with ``model/lm/q4_kernel.c`` where it builds (``decode_kernel`` says which ran).
``llamacpp_*`` time llama.cpp on the same GGUF with the same threads, through
``bench/llamacpp_decode.py`` in the venv ``scripts/setup_llamacpp.sh`` builds; where that is not there,
they are null and ``llamacpp_reason`` says why.

Every timed answer is exactly ``--max-new-tokens`` long (``min_new_tokens``). Times are medians over
``--repeats`` runs after one warm-up of each path (the first call in a process pays one-off allocation
and kernel set-up: ``cold_first_answer_s``). ``encode_s`` runs the project's BEV encoder (default
``BevEncoderConfig``, random weights: latency does not depend on the values) on six random images with
the demo rig's calibration. Beside the model figures it measures the machine: fp32 matmul GFLOP/s and
memory read bandwidth, and what prefill and decode achieve against them.

``OMP_WAIT_POLICY`` defaults to PASSIVE here: with OpenMP threads spinning at barriers, a CPU shared
with other busy processes made 2-thread decoding ~10x slower than 1 thread; passive waiting removes
that. The run records the load average and idle CPU share it saw, and gives every figure again from
process CPU seconds per thread (``cpu_s``): with ``--threads 1`` that is the wall time on a core of
one's own, which other users' load barely moves; with more threads it is a lower bound (serial parts
count once).
"""

from __future__ import annotations

import os

# The caller's setting, before the default below: llama.cpp runs with the caller's, not the bench's.
CALLER_OMP_WAIT_POLICY = os.environ.get("OMP_WAIT_POLICY")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when the OpenMP runtime loads, with torch

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from model.lm.bevlm import BevLM, BevLmConfig, BevPrefix  # noqa: E402
from model.lm.llm import SmolLM2Spec, load_llm, smollm2_gguf_path  # noqa: E402
from model.lm.projector import ProjectorConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LLAMACPP_VENV_PYTHON = REPO / ".venv-llamacpp" / "bin" / "python"
QUESTION_1 = "Describe the scene around the ego car in detail."
QUESTION_2 = "What actions could the ego vehicle take, and why?"
# The fixed agreement set: every question on each of AGREEMENT_SAMPLES camera batches (24 answers).
AGREEMENT_QUESTIONS = (
    "Are there moving cars to the back right of the ego car?",
    "What are objects to the front left of the ego car?",
    "Is there a pedestrian in front of the ego car?",
    "What actions could the ego vehicle take, and why?",
    "Predict the behavior of the ego vehicle.",
    "Describe the scene around the ego car in detail.",
)
AGREEMENT_SAMPLES = 4


def median_times(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall seconds and median process CPU seconds per thread of ``fn``."""
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append((time.process_time() - c0) / torch.get_num_threads())
    return statistics.median(walls), statistics.median(cpus)


def cpu_times() -> tuple[int, int]:
    """(idle, total) jiffies of all CPUs since boot, from /proc/stat."""
    with open("/proc/stat") as f:
        values = [int(v) for v in f.readline().split()[1:]]
    return values[3] + values[4], sum(values)


def machine_matmul_gflops(repeats: int) -> tuple[float, float]:
    """fp32 GEMM at a prefill-like shape, (2048 x 576) @ (576 x 1536): GFLOP/s by wall and CPU time."""
    a, b = torch.randn(2048, 576), torch.randn(576, 1536)
    a @ b
    flops = 10 * 2 * 2048 * 576 * 1536
    wall, cpu = median_times(lambda: [a @ b for _ in range(10)], repeats)
    return flops / wall / 1e9, flops / cpu / 1e9


def machine_read_gbs(repeats: int) -> tuple[float, float]:
    """Streaming read of 512 MB (larger than any cache), as decode reads the weights: GB/s."""
    x = torch.ones(128 * 1024 * 1024)  # touched, so the pages are real
    x.sum()
    wall, cpu = median_times(x.sum, repeats)
    return x.numel() * 4 / wall / 1e9, x.numel() * 4 / cpu / 1e9


def camera_batch(image_hw: tuple[int, int], seed: int = 0):
    from model.bev.inputs import CameraBatch
    from model.data.rig import make_rig
    from model.data.sample import CAMERA_NAMES

    h, w = image_hw
    rig = make_rig(scale=w / 1600)
    Ks, Ts = [], []
    for name in CAMERA_NAMES:
        cam = rig[name]
        Ks.append(np.diag([w / cam.width, h / cam.height, 1.0]) @ cam.K)
        Ts.append(cam.T_ego_from_cam)
    g = torch.Generator().manual_seed(seed)
    return CameraBatch(
        images=torch.randn(1, len(CAMERA_NAMES), 3, h, w, generator=g),
        K=torch.from_numpy(np.stack(Ks)).float()[None],
        T_ego_from_cam=torch.from_numpy(np.stack(Ts)).float()[None],
    )


@torch.no_grad()
def answers_equal_share(model: BevLM, fp32: BevLM, samples: list[torch.Tensor], max_new_tokens: int) -> float:
    """Share of greedy answers (their token ids) that ``model`` and ``fp32`` give alike: every question of
    AGREEMENT_QUESTIONS on every sample's BEV tokens (1, N, hidden), each answer on its own prefix."""
    equal = []
    for tokens in samples:
        prefix, prefix_fp32 = model.prefill(tokens), fp32.prefill(tokens)
        for question in AGREEMENT_QUESTIONS:
            answer = model.answer(prefix, question, max_new_tokens)
            reference = fp32.answer(prefix_fp32, question, max_new_tokens)
            equal.append(answer.token_ids == reference.token_ids)
    return sum(equal) / len(equal)


def llamacpp_figures(python: Path, threads: int, repeats: int) -> dict[str, object]:
    """llama.cpp's decode and prefill on SmolLM2's GGUF from bench/llamacpp_decode.py, run by ``python``
    (the llama-cpp-python venv); null figures and the reason where it cannot run."""
    null: dict[str, object] = {"llamacpp_tokens_per_s": None, "llamacpp_prefill_625_s": None}
    setup = "scripts/setup_llamacpp.sh builds llama-cpp-python into .venv-llamacpp"
    if not python.is_file():
        return null | {"llamacpp_reason": f"{python} not found ({setup})"}
    probe = subprocess.run([str(python), "-c", "import llama_cpp"], capture_output=True, text=True)
    if probe.returncode != 0:
        why = (probe.stderr.strip().splitlines() or ["no error text"])[-1]
        return null | {"llamacpp_reason": f"llama_cpp does not import in {python}: {why} ({setup})"}
    with tempfile.TemporaryDirectory(prefix="bench_llamacpp_") as tmp:
        json_path = Path(tmp) / "llamacpp.json"
        script = REPO / "bench" / "llamacpp_decode.py"
        cmd = [str(python), str(script), "--gguf", str(smollm2_gguf_path()), "--threads", str(threads)]
        cmd += ["--repeats", str(repeats), "--json-out", str(json_path)]
        # llama.cpp's CPU backend is OpenMP too, and OMP_WAIT_POLICY=PASSIVE (this bench's default for
        # torch) made it decode 37 instead of 106 tokens/s on 2 threads here: it runs as a user runs it,
        # with the wait policy the caller gave (none: the OpenMP runtime's own).
        env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
        if CALLER_OMP_WAIT_POLICY is not None:
            env["OMP_WAIT_POLICY"] = CALLER_OMP_WAIT_POLICY
        run = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if run.returncode != 0 or not json_path.is_file():
            why = (run.stderr.strip().splitlines() or ["no error text"])[-1]
            return null | {"llamacpp_reason": f"bench/llamacpp_decode.py failed ({run.returncode}): {why}"}
        policy = CALLER_OMP_WAIT_POLICY or "unset (the OpenMP runtime's default)"
        figures = json.loads(json_path.read_text())
        return figures | {"llamacpp_reason": None, "llamacpp_omp_wait_policy": policy}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--max-new-tokens", type=int, default=20)
    parser.add_argument("--skip-2500", action="store_true", help="leave out the 2,500-token figures")
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    parser.add_argument(
        "--llamacpp-python",
        type=Path,
        default=LLAMACPP_VENV_PYTHON if LLAMACPP_VENV_PYTHON.is_file() else Path(sys.executable),
        help="a Python with llama-cpp-python (default: .venv-llamacpp's where it exists, else this one)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    r, n_new = args.repeats, args.max_new_tokens
    out: dict[str, object] = {
        "threads": args.threads,
        "omp_wait_policy": os.environ["OMP_WAIT_POLICY"],
        "repeats": r,
        "max_new_tokens": n_new,
    }
    cpu_s: dict[str, float] = {}

    def timed(key: str, fn: Callable[[], object]) -> float:
        out[key], cpu_s[key] = median_times(fn, r)
        return out[key]

    def timed_in_turns(fns: dict[str, Callable[[], object]]) -> None:
        """Medians of several calls run in turns, one of each per repeat: load that comes and goes on a
        shared machine then falls on all of them alike, so their ratios stay side by side."""
        walls: dict[str, list[float]] = {key: [] for key in fns}
        cpus: dict[str, list[float]] = {key: [] for key in fns}
        for _ in range(r):
            for key, fn in fns.items():
                wall, cpu = median_times(fn, 1)
                walls[key].append(wall)
                cpus[key].append(cpu)
        for key in fns:
            out[key], cpu_s[key] = statistics.median(walls[key]), statistics.median(cpus[key])

    idle0, total0 = cpu_times()
    t0 = time.perf_counter()
    llm = load_llm(SmolLM2Spec(packed=True))  # the default answering path
    out["llm_load_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    llm_fp32 = load_llm(SmolLM2Spec())  # the reference path
    out["llm_fp32_load_s"] = time.perf_counter() - t0
    out["llm"] = llm.name
    assert llm.decode is not None
    out["packed_linears"] = llm.decode.packed_linears
    out["packed_added_mb"] = llm.decode.added_bytes / 1e6  # memory beside the fp32 weights
    out["decode_path"] = (
        "fused step (model.lm.packed.DecodeStep)"
        if llm.decode.step is not None
        else f"per-layer PackedLinear ({llm.decode.why_not_fused})"
    )
    out["decode_kernel"] = llm.decode.kernel_name
    out["decode_kernel_missing_reason"] = llm.decode.why_no_kernel
    # torch's own int4 kernel on the same 4-bit weights: what the C kernel is measured against.
    llm_int4 = load_llm(SmolLM2Spec(packed=True, c_kernel=False))

    try:
        from model.bev.encoder import BevEncoder, BevEncoderConfig

        enc_config = BevEncoderConfig()
        torch.manual_seed(0)
        encoder = BevEncoder(enc_config).eval()
        batch = camera_batch(enc_config.image_hw)
        channels, bev_hw = enc_config.embed_dim, (enc_config.grid.rows, enc_config.grid.cols)
        out["encoder"] = f"BevEncoder {bev_hw[0]}x{bev_hw[1]}x{channels}, {enc_config.num_layers} layers"
    except ImportError as e:  # the encoder is another part of the project
        encoder, batch, channels, bev_hw = None, None, 128, (50, 50)
        out["encoder"] = f"unavailable ({e}); encode_s is null"

    model = BevLM(encoder, llm, BevLmConfig(bev_channels=channels, bev_hw=bev_hw))
    model_fp32 = BevLM(encoder, llm_fp32, model.config)
    fp32_modules = model_fp32.trainable_modules()
    for name, module in model.trainable_modules().items():  # the same projector and markers on both
        fp32_modules[name].load_state_dict(module.state_dict())
    model_int4 = BevLM(encoder, llm_int4, model.config)
    for name, module in model_int4.trainable_modules().items():
        module.load_state_dict(model.trainable_modules()[name].state_dict())
    out["bev_tokens"] = model.num_bev_tokens

    @torch.no_grad()
    def encode(seed: int = 0) -> torch.Tensor:  # (1, C, H, W); seed 0 is the timed sample
        if encoder is None:
            return torch.randn(1, channels, *bev_hw, generator=torch.Generator().manual_seed(seed))
        return model.encode(batch if seed == 0 else camera_batch(enc_config.image_hw, seed))

    @torch.no_grad()
    def first_answer():
        prefix = model.prefill(model.tokens(encode()))
        return prefix, model.answer(prefix, QUESTION_1, n_new, min_new_tokens=n_new)

    t0 = time.perf_counter()
    prefix, _ = first_answer()
    out["cold_first_answer_s"] = time.perf_counter() - t0
    if encoder is not None:
        timed("encode_s", encode)
    else:
        out["encode_s"] = None
    timed("first_answer_s", first_answer)
    bev_tokens = model.tokens(encode()).detach()
    followup = model.answer(prefix, QUESTION_2, n_new, min_new_tokens=n_new)
    out["followup_tokens"] = len(followup.token_ids)
    out["followup_text"] = followup.text
    timed("followup_no_capture_s", lambda: model.answer(prefix, QUESTION_2, n_new, False, n_new))
    timed("reprefill_answer_s", lambda: model.answer(bev_tokens, QUESTION_2, n_new, min_new_tokens=n_new))
    # The fp32 path on the same BEV tokens (warmed up first), in turns with the default path. Decode: the
    # follow-up minus a one-token answer (the same question prefill), per extra token.
    prefix_fp32: BevPrefix = model_fp32.prefill(bev_tokens)
    model_fp32.answer(prefix_fp32, QUESTION_2, n_new, min_new_tokens=n_new)
    prefix_int4 = model_int4.prefill(bev_tokens)
    model_int4.answer(prefix_int4, QUESTION_2, n_new, min_new_tokens=n_new)
    timed_in_turns(
        {
            "followup_answer_s": lambda: model.answer(prefix, QUESTION_2, n_new, min_new_tokens=n_new),
            "one_token_followup_s": lambda: model.answer(prefix, QUESTION_2, 1, min_new_tokens=1),
            "followup_int4pack_answer_s": lambda: model_int4.answer(
                prefix_int4, QUESTION_2, n_new, min_new_tokens=n_new
            ),
            "one_token_followup_int4pack_s": lambda: model_int4.answer(
                prefix_int4, QUESTION_2, 1, min_new_tokens=1
            ),
            "followup_fp32_answer_s": lambda: model_fp32.answer(
                prefix_fp32, QUESTION_2, n_new, min_new_tokens=n_new
            ),
            "one_token_followup_fp32_s": lambda: model_fp32.answer(
                prefix_fp32, QUESTION_2, 1, min_new_tokens=1
            ),
            "prefill_bev_625_s": lambda: model.prefill(bev_tokens),
            "prefill_bev_625_fp32_s": lambda: model_fp32.prefill(bev_tokens),
        }
    )
    with torch.no_grad():
        samples = [model.tokens(encode(seed)) for seed in range(1, AGREEMENT_SAMPLES + 1)]
    head = llm.decode.head
    steps0, rechecks0 = head.steps, head.rechecks
    out["answers_equal_fp32_share"] = answers_equal_share(model, model_fp32, samples, n_new)
    out["answers_compared"] = len(samples) * len(AGREEMENT_QUESTIONS)
    rechecks = head.rechecks - rechecks0
    # Steps whose near tie was decided again on the fp32 weights (a redone step reads the head twice).
    out["recheck_margin"] = llm.decode.recheck_margin
    out["decode_threads"] = llm.decode.threads
    out["recheck_share"] = rechecks / max(1, head.steps - steps0 - rechecks)
    # The same answers without the recheck: what it buys.
    llm_no_recheck = replace(llm, decode=replace(llm.decode, recheck_margin=0.0))
    model_no_recheck = BevLM(encoder, llm_no_recheck, model.config)
    for name, module in model_no_recheck.trainable_modules().items():
        module.load_state_dict(model.trainable_modules()[name].state_dict())
    out["answers_equal_fp32_share_no_recheck"] = answers_equal_share(
        model_no_recheck, model_fp32, samples, n_new
    )

    if not args.skip_2500:
        projector = ProjectorConfig(token_grid=(50, 50))
        model_2500 = BevLM(None, llm, BevLmConfig(bev_channels=channels, bev_hw=bev_hw, projector=projector))
        with torch.no_grad():
            tokens_2500 = model_2500.tokens(encode())
        prefix_2500 = model_2500.prefill(tokens_2500)  # warm-up
        timed("prefill_bev_2500_s", lambda: model_2500.prefill(tokens_2500))
        timed(
            "followup_2500_s", lambda: model_2500.answer(prefix_2500, QUESTION_2, n_new, min_new_tokens=n_new)
        )
        timed(
            "reprefill_2500_s",
            lambda: model_2500.answer(tokens_2500, QUESTION_2, n_new, min_new_tokens=n_new),
        )
        # The paper's multi-view ViT input: 6 views x 3 tiles x 256 tokens = 4,608 image tokens (plus the
        # same text around them), as one LLM prefill.
        text = len(model.prefix_ids) - model.num_bev_tokens
        hidden = llm.hidden_size
        embeds = torch.randn(1, 4608 + text, hidden, generator=torch.Generator().manual_seed(0)) * 0.02

        @torch.no_grad()
        def prefill_4608() -> None:
            llm.model.model(inputs_embeds=embeds, use_cache=True)

        prefill_4608()
        timed("prefill_image_4608_s", prefill_4608)

    # Derived figures, from wall times and (cpu_s) from CPU times.
    cfg = llm.model.config
    layers, hidden, inter = cfg.num_hidden_layers, cfg.hidden_size, cfg.intermediate_size
    kv_dim = cfg.num_key_value_heads * hidden // cfg.num_attention_heads
    layer_params = 2 * hidden * hidden + 2 * hidden * kv_dim + 3 * hidden * inter
    weight_bytes = (layers * layer_params + cfg.vocab_size * hidden) * 4  # fp32; lm_head read per token
    packed_bytes = llm.decode.bytes_per_token  # 4-bit linears + the int8 head and its candidates' rows
    head = llm.decode.head
    # Steps where the int8 head's bounds could not decide and the fp32 head ran too (model.lm.packed).
    out["head_fallback_share"] = head.fallbacks / head.steps if head is not None and head.steps else None

    def prefill_flops(length: int) -> float:  # weight matmuls + causal attention (QK^T and AV)
        return 2.0 * layers * layer_params * length + 2.0 * layers * length * length * hidden

    decode_steps = max(1, len(followup.token_ids) - 1)
    for times in (out, cpu_s):
        times["cache_speedup"] = times["reprefill_answer_s"] / times["followup_answer_s"]
        times["decode_tokens_per_s"] = decode_steps / max(
            1e-9, times["followup_answer_s"] - times["one_token_followup_s"]
        )
        times["decode_fp32_tokens_per_s"] = decode_steps / max(
            1e-9, times["followup_fp32_answer_s"] - times["one_token_followup_fp32_s"]
        )
        times["decode_speedup_vs_fp32"] = times["decode_tokens_per_s"] / times["decode_fp32_tokens_per_s"]
        times["decode_int4pack_tokens_per_s"] = decode_steps / max(
            1e-9, times["followup_int4pack_answer_s"] - times["one_token_followup_int4pack_s"]
        )
        times["decode_speedup_vs_int4pack"] = (
            times["decode_tokens_per_s"] / times["decode_int4pack_tokens_per_s"]
        )
        times["decode_achieved_gbs"] = packed_bytes * times["decode_tokens_per_s"] / 1e9
        times["decode_fp32_achieved_gbs"] = weight_bytes * times["decode_fp32_tokens_per_s"] / 1e9
        times["prefill_625_achieved_gflops"] = (
            prefill_flops(len(model.prefix_ids)) / times["prefill_bev_625_s"] / 1e9
        )
        if not args.skip_2500:
            times["cache_speedup_2500"] = times["reprefill_2500_s"] / times["followup_2500_s"]
            times["prefill_2500_achieved_gflops"] = (
                prefill_flops(len(model_2500.prefix_ids)) / times["prefill_bev_2500_s"] / 1e9
            )
    for key in ("prefill_bev_2500_s", "followup_2500_s", "reprefill_2500_s", "prefill_image_4608_s"):
        out.setdefault(key, None)
    out["machine_matmul_gflops"], cpu_s["machine_matmul_gflops"] = machine_matmul_gflops(r)
    out["machine_read_gbs"], cpu_s["machine_read_gbs"] = machine_read_gbs(r)
    out["weight_bytes_per_token"], out["weight_bytes_per_token_fp32"] = packed_bytes, weight_bytes
    for times in (out, cpu_s):
        # What decoding could reach if it did nothing but stream the weights it reads once per token.
        times["bandwidth_bound_tokens_per_s"] = times["machine_read_gbs"] * 1e9 / packed_bytes
        times["bandwidth_bound_share"] = times["decode_tokens_per_s"] / times["bandwidth_bound_tokens_per_s"]
        times["decode_fp32_bound_tokens_per_s"] = times["machine_read_gbs"] * 1e9 / weight_bytes
    idle1, total1 = cpu_times()
    out["cpu_idle_share"] = (idle1 - idle0) / max(1, total1 - total0)  # < 0.1: others kept the cores busy
    out["load_average_1min"] = os.getloadavg()[0]
    # After the idle share: llama.cpp's own process is this bench's load, not other users'.
    out |= llamacpp_figures(args.llamacpp_python, args.threads, r)
    if out["llamacpp_tokens_per_s"] is not None:
        out["decode_over_llamacpp"] = out["decode_tokens_per_s"] / out["llamacpp_tokens_per_s"]
    out["cpu_s"] = cpu_s
    print(json.dumps(_rounded(out), indent=1))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(_rounded(out)))


def _rounded(value: object) -> object:
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    return value


if __name__ == "__main__":
    main()
