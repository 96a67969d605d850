"""Time the viewer server-side; prints JSON.

    .venv/bin/python bench/viewer.py [--dataroot data/demo] [--llm smollm2] [--switches 10] [--questions 3]
        [--skip-overlays] [--json-out PATH]

- ``sample_switch_ms``: a tab switching key frame (images loaded and resized, boxes and heatmap drawn
  on the six cameras, the mosaic encoded, boxes / frustum images / LIDAR / ground heatmap pushed to the
  3D scene), measured on an in-process viser server; ``cold`` = first visit of a sample, ``warm`` = its
  images already cached; ``with_world`` = warm switches with the generated world shown in the 3D view
  (``world_shown_first_ms``: ticking World, which uploads the scene's layers). Goal ≤ 300 ms.
- ``overlays``: bench/overlays.py's comparison of our box + heatmap drawing with nuscenes-devkit's
  ``render_sample_data`` for the same boxes (``speedup_vs_devkit``; goal ≥ 10x).
- ``counterfactual_s``: the counterfactual round trip through ``Session.counterfactual`` (rebuild of the
  generated world, remove the nearest object, re-render six cameras with the generator's renderer,
  re-encode with the history rule, re-ask the distilled model a short question): median seconds, with
  the render and the re-encode + answer parts, after one warm-up edit (world rebuild, renderer caches).
  Goal ≤ 4 s.
- ``maps_s``: after an answer, each method's first whole-answer map (``rollout_s``, ``relevancy_s``,
  ``tam_s``), a switch to another answer token on the default method (``token_switch_s``) and the
  faithfulness score (``faithfulness_s``), medians. Goal ≤ 3 s each.
- ``closed_loop_replay_s``: Run scenario through ``Session.run_scenario``: both planners drive a
  stationary-hazard scenario (a fresh jitter seed per run, so nothing is cached), median seconds and
  per model; ``cached_ms`` is a second look at a finished scenario.
- ``question_ms``: question -> answer + heatmap through ``Session.ask`` for the first question on a
  sample (BEV encoding + prefix prefill + answer) and follow-ups (cached prefix), with and without the
  faithfulness check. Goal: follow-up ≤ 1.5 s.

The models are the checkpoints under ``checkpoints/`` (seeded random weights where missing, as the
viewer does); their state is reported.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(1, str(REPO / "bench"))

QUESTIONS = (
    "Are there moving cars to the front of the ego car?",
    "What are objects to the front left of the ego car?",
    "Predict the behavior of the ego vehicle.",
    "Is there a pedestrian to the back of the ego car?",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataroot", type=Path, default=REPO / "data" / "demo")
    parser.add_argument("--version")
    parser.add_argument("--llm", default="smollm2")
    parser.add_argument("--switches", type=int, default=10, help="sample switches timed")
    parser.add_argument("--questions", type=int, default=3, help="follow-up questions timed per variant")
    parser.add_argument("--counterfactuals", type=int, default=3, help="counterfactual round trips timed")
    parser.add_argument("--replays", type=int, default=2, help="closed-loop scenarios timed (Run scenario)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-overlays", action="store_true", help="leave out the devkit comparison")
    parser.add_argument("--json-out", type=Path, help="also write the JSON object to this file")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    backend, load_s = _backend(args)
    try:
        result = {
            "dataroot": str(args.dataroot),
            "llm": backend.models.llm.name,
            "models": {n: str(m.source) for n, m in backend.models.models.items()},
            "bev_tokens": next(iter(backend.models.models.values())).model.num_bev_tokens,
            "threads": args.threads,
            "startup_s": round(load_s, 2),
            # Questions first: the switch timing's tab encodes samples ahead, which would warm the cache.
            "question_ms": _time_questions(backend, args.questions),
            "maps_s": _time_maps(backend, args.questions),
            "counterfactual_s": _time_counterfactuals(backend, args.counterfactuals),
            "closed_loop_replay_s": _time_replays(backend, args.replays),
            "sample_switch_ms": _time_switches(backend, args.switches),
        }
    finally:
        backend.close()
    if not args.skip_overlays:
        result["overlays"] = _time_overlays()
    print(json.dumps(result, indent=2))
    if args.json_out is not None:
        args.json_out.write_text(json.dumps(result))


def _backend(args):
    from app.config import resolve_dataset
    from app.models import load_models
    from app.session import Backend
    from model.lm.llm import llm_spec_from_arg, load_llm

    t0 = time.perf_counter()
    if not args.dataroot.exists():
        from model.data.world.generate import ensure_demo

        ensure_demo(args.dataroot)
    paths = resolve_dataset(args.dataroot, args.version, None)
    llm = load_llm(llm_spec_from_arg(args.llm, packed=True))  # as serve.py loads it by default
    checkpoints = {
        "baseline": REPO / "checkpoints" / "baseline",
        "distilled": REPO / "checkpoints" / "distilled",
    }
    models = load_models(llm, checkpoints)  # a missing checkpoint stops the bench (ModelLoadError)
    backend = Backend.open(paths, models)
    return backend, time.perf_counter() - t0


def _time_switches(backend, switches: int) -> dict:
    """``Session.select_sample`` + ``TabUi._show`` (what the tab's refresh thread runs for a slider
    move), synchronously, on an in-process server."""
    import viser

    from app.panels import TabUi

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        tab = TabUi(server, backend)
        session = tab.session
        count = min(switches, session.num_samples)

        def switch(i: int) -> float:
            t0 = time.perf_counter()
            session.select_sample(i)
            tab._show()
            return time.perf_counter() - t0

        backend._images.clear()  # cold: images decoded and resized on the switch
        cold = [switch(i) for i in range(count)]
        warm = [switch(i) for _ in range(2) for i in range(count)]
        # After an answer on sample 0: its heatmap on the ground, in the six cameras and in the panel.
        session.select_sample(0)
        if not session.ask(QUESTIONS[0], with_faithfulness=False).ok:
            raise RuntimeError("question failed")
        switch(0)  # first draw computes the faithfulness score; later ones reuse it
        with_heatmap = []
        for _ in range(5):
            switch(1)
            with_heatmap.append(switch(0))
        # The generated world in the 3D view (road, buildings, class meshes): its first showing uploads
        # the scene's layers once; switches after it move them by the new ego pose.
        world_first, world_warm = None, []
        if not isinstance(backend.world, str):
            t0 = time.perf_counter()
            tab.show_world.value = True  # in process, the callback runs at once
            world_first = time.perf_counter() - t0
            world_warm = [switch(i) for _ in range(2) for i in range(count)]
        tab.close(wait=True)
    finally:
        server.stop()
    return {
        "samples": count,
        "cold_median": round(statistics.median(cold) * 1e3, 1),
        "warm_median": round(statistics.median(warm) * 1e3, 1),
        "warm_max": round(max(warm) * 1e3, 1),
        "with_heatmap_median": round(statistics.median(with_heatmap) * 1e3, 1),
        "world_shown_first_ms": None if world_first is None else round(world_first * 1e3, 1),
        "with_world_median": round(statistics.median(world_warm) * 1e3, 1) if world_warm else None,
        "with_world_max": round(max(world_warm) * 1e3, 1) if world_warm else None,
    }


def _time_questions(backend, follow_ups: int) -> dict:
    """As the GUI does it: the answer and its map first, then the faithfulness score."""
    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    session.set_model_choice("distilled")
    out: dict[str, object] = {}
    # Sample 0 has no previous key frame; sample 2 also encodes its predecessor (temporal input).
    for index in sorted({0, min(2, session.num_samples - 1)}):
        session.select_sample(index)
        answer_times, faith_times, tokens, encode = [], [], [], 0.0
        for i in range(follow_ups + 1):
            t0 = time.perf_counter()
            result = session.ask(QUESTIONS[i % len(QUESTIONS)], with_faithfulness=False)
            view = session.heatmap(with_faithfulness=False)
            t1 = time.perf_counter()
            if not result.ok or view is None:
                raise RuntimeError(f"question failed: {result.message}")
            session.heatmap(with_faithfulness=True)
            faith_times.append(time.perf_counter() - t1)
            answer_times.append(t1 - t0)
            qa = result.answers[0].qa
            encode = encode or qa.encode_s
            tokens.append(len(qa.answer.token_ids))
        out[f"sample_{index}"] = {
            "first_answer_and_heatmap_ms": round(answer_times[0] * 1e3),
            "first_bev_encode_ms": round(encode * 1e3),
            "follow_up_answer_and_heatmap_median_ms": round(statistics.median(answer_times[1:]) * 1e3),
            "faithfulness_median_ms": round(statistics.median(faith_times) * 1e3),
            "answer_tokens": tokens,
        }
    return out


def _time_maps(backend, runs: int) -> dict:
    """What a user waits for after an answer: each method's map of the whole answer the first time it is
    asked (``rollout_s``, ``relevancy_s``, ``tam_s``), a switch to another answer token (``token_switch_s``)
    and the faithfulness score of the default map (``faithfulness_s``), through ``Session.heatmap`` as
    the panel calls it; medians over ``runs`` fresh answers."""
    from model.lm.attribution import MapMethod

    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    session.set_model_choice("distilled")
    times: dict[str, list[float]] = {}

    def timed(key: str, **kwargs) -> None:
        t0 = time.perf_counter()
        if session.heatmap(**kwargs) is None:
            raise RuntimeError(f"no map for {key}")
        times.setdefault(key, []).append(time.perf_counter() - t0)

    for i in range(runs):
        session.select_sample(i % session.num_samples)
        result = session.ask(QUESTIONS[1], with_faithfulness=False)  # an open answer: several tokens
        if not result.ok:
            raise RuntimeError(f"question failed: {result.message}")
        timed("faithfulness_s", with_faithfulness=True)
        for method in (MapMethod.ROLLOUT, MapMethod.RELEVANCY, MapMethod.TAM):
            timed(f"{method.value}_s", method=method, with_faithfulness=False)
        timed("token_switch_s", token=min(1, len(session.answer_tokens()) - 1), with_faithfulness=False)
    return {key: round(statistics.median(v), 2) for key, v in times.items()} | {"runs": runs}


def _time_counterfactuals(backend, runs: int) -> dict:
    """Remove one object after another from key frame 2 (history applies) and re-ask QUESTIONS[0]."""
    from app.probes import RemoveObject

    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    session.set_model_choice("distilled")
    if session.probe_unavailable() is not None:
        return {"skipped": session.probe_unavailable()}
    session.select_sample(min(2, session.num_samples - 1))
    if not session.ask(QUESTIONS[0], with_faithfulness=False).ok:
        raise RuntimeError("question failed")
    boxes = sorted(session.view().sample.boxes, key=lambda b: b.distance)
    totals, renders, answers = [], [], []
    session.counterfactual(RemoveObject(boxes[-1].token))  # warms the world rebuild and renderer caches
    for box in boxes[:runs]:
        view = session.counterfactual(RemoveObject(box.token))
        totals.append(view.seconds)
        renders.append(view.render_s)
        answers.append(view.answer_s)
        session.restore()
    return {
        "runs": len(totals),
        "median_s": round(statistics.median(totals), 2),
        "render_median_s": round(statistics.median(renders), 2),
        "encode_and_answer_median_s": round(statistics.median(answers), 2),
    }


def _time_replays(backend, runs: int) -> dict:
    """``Session.run_scenario`` (what Run scenario starts): both planners drive a stationary-hazard
    scenario, a new jitter seed each time so the replay cache never answers; then a cached second look."""
    session = backend.new_session()
    if session.replay_unavailable() is not None:
        return {"skipped": session.replay_unavailable()}
    totals, per_model = [], {}
    for seed in range(runs):
        t0 = time.perf_counter()
        replay = session.run_scenario("stationary", 0, 100 + seed)
        totals.append(time.perf_counter() - t0)
        for name, run in replay.runs.items():
            per_model.setdefault(name, []).append(run.seconds)
    t0 = time.perf_counter()
    session.run_scenario("stationary", 0, 100)
    cached = time.perf_counter() - t0
    return {
        "runs": len(totals),
        "median_s": round(statistics.median(totals), 2),
        "per_model_median_s": {n: round(statistics.median(v), 2) for n, v in per_model.items()},
        "cached_ms": round(cached * 1e3, 1),
    }


def _time_overlays() -> dict:
    import tempfile

    import overlays as overlay_bench

    with tempfile.TemporaryDirectory(prefix="bench_viewer_") as tmp:
        sample = overlay_bench._write_scene(Path(tmp))
        ours = overlay_bench._time_ours(sample, 10)
        devkit = overlay_bench._time_devkit(Path(tmp), 3)
    ratio = None
    if devkit is not None:
        ratio = round(devkit["render_sample_data_ms"] / ours["ours"]["decode_and_boxes_ms"], 1)
    return {**ours, "devkit": devkit, "speedup_vs_devkit": ratio}


if __name__ == "__main__":
    main()
