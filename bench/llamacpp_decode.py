"""llama.cpp (llama-cpp-python) on a GGUF: greedy decode speed and a 625-token prefill; prints one JSON
object. Standalone (no torch, no project imports), so that it runs in the separate venv that
``scripts/setup_llamacpp.sh`` builds; ``bench/qa_latency.py`` runs it there as a subprocess.

    .venv-llamacpp/bin/python bench/llamacpp_decode.py --gguf PATH [--threads 2] [--tokens 64]

Decode: after a short chat prompt, ``--tokens`` greedy tokens (end-of-turn tokens suppressed, so every
answer is that long) minus a one-token answer on the same prompt, per extra token. llama-cpp-python
keeps the prompt's KV cache between calls with the same prompt, so both timed calls evaluate the same
single prompt token and their difference is decoding alone. Times are medians of ``--repeats`` after
one warm-up.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

SYSTEM = "You are a driving assistant. Answer questions about the scene around the ego car."
QUESTION = "What actions could the ego vehicle take, and why?"
PREFILL_TOKENS = 625
FILLER = "The ego car drives along a street with parked cars, a bus, pedestrians and traffic cones. "


def chatml(system: str, user: str) -> str:
    """The ChatML prompt SmolLM2 was tuned on, ending where the assistant's answer starts."""
    return (
        f"<|im_start|>system\n{system}<|im_end|>\n<|im_start|>user\n{user}<|im_end|>\n<|im_start|>assistant\n"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--gguf", type=Path, required=True)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--tokens", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json-out", type=Path)
    args = parser.parse_args()

    import llama_cpp

    llm = llama_cpp.Llama(
        model_path=str(args.gguf),
        n_ctx=2048,
        n_threads=args.threads,
        n_threads_batch=args.threads,
        seed=0,
        verbose=False,
    )
    end_ids = {llm.token_eos()}
    for marker in (b"<|im_end|>", b"<|endoftext|>"):  # SmolLM2's end-of-turn tokens
        end_ids.update(llm.tokenize(marker, add_bos=False, special=True))
    no_end = {token: -1e9 for token in end_ids}
    prompt = llm.tokenize(chatml(SYSTEM, QUESTION).encode(), add_bos=False, special=True)

    def answer(max_tokens: int) -> float:
        t0 = time.perf_counter()
        llm.create_completion(prompt, max_tokens=max_tokens, temperature=0.0, logit_bias=no_end)
        return time.perf_counter() - t0

    answer(args.tokens)  # warm-up; also leaves the prompt's KV cache in place for the timed calls
    long = statistics.median(answer(args.tokens) for _ in range(args.repeats))
    one = statistics.median(answer(1) for _ in range(args.repeats))

    # A chat prompt cut to PREFILL_TOKENS tokens: only its length matters to a prefill's time.
    long_prompt = llm.tokenize(chatml(SYSTEM, FILLER * 80).encode(), add_bos=False, special=True)
    long_prompt = long_prompt[:PREFILL_TOKENS]

    def prefill() -> float:
        llm.reset()  # forget the cached prompt: all PREFILL_TOKENS are evaluated
        t0 = time.perf_counter()
        llm.create_completion(long_prompt, max_tokens=1, temperature=0.0)
        return time.perf_counter() - t0

    prefill()
    out = {
        "llamacpp_version": llama_cpp.__version__,
        "llamacpp_threads": args.threads,
        "llamacpp_tokens_per_s": (args.tokens - 1) / max(1e-9, long - one),
        "llamacpp_prefill_625_s": statistics.median(prefill() for _ in range(args.repeats)),
    }
    print(json.dumps(out, indent=1))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(out))


if __name__ == "__main__":
    main()
