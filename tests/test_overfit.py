"""End to end on generated data: a tiny BevLM (real BEV encoder from the six images, tiny frozen LLM)
overfits a balanced handful of the generator's DriveLM existence questions. Before training it answers
at chance; the LLM gets no gradient while every encoder parameter does; after a bounded seeded Adam
run it answers all of them right, and deterministically.

The handful includes questions asked on two samples with opposite answers ("Are there parked trucks
to the back of the ego car?" Yes on one key frame, No on another), so the question text alone cannot
score 100 %: the answers have to come from the images, through the encoder."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from pathlib import Path

import pytest
import torch

from model.assemble import build_bevlm
from model.bev.history import eval_mode
from model.bev.inputs import CameraBatch, samples_to_batch
from model.config import ModelConfig
from model.data.drivelm import iter_qa, load_drivelm
from model.data.existence_query import parse_existence_question
from model.data.nuscenes import NuScenes
from model.data.sample import Sample
from model.data.split import find_drivelm, find_version
from model.data.world.__main__ import main as generate_main
from model.lm.bevlm import BevLM
from model.lm.llm import LoadedLlm, TinySpec, load_llm
from model.train.config import OptimConfig, tiny_preset
from model.train.loop import lr_factor

YES, NO = "Yes.", "No."
PER_ANSWER = 4  # questions answered "Yes." and as many answered "No."
MAX_CONFLICTS = 2  # questions asked on two samples with opposite answers, at most
# Full-batch Adam steps at peak lr LR with the training stages' cosine decay (model.train.loop.lr_factor).
# At a constant lr Adam's loss spikes knocked 8/8 back to 5/8 now and then; decayed, model seeds 0-5
# all reached 8/8 by step 160 and kept it: STEPS leaves about twice that.
STEPS, LR, SEED = 300, 5e-3, 0


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One thread: ops this small gain nothing from a second one (and tiny_preset says threads=1)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@dataclasses.dataclass(frozen=True)
class Handful:
    samples: list[Sample]  # the key frames the questions are about, in scene order
    questions: list[list[str]]  # per sample
    answers: list[list[str]]  # per sample, YES or NO

    @property
    def flat(self) -> list[tuple[int, str, str]]:  # (sample index, question, answer)
        return [
            (i, q, a)
            for i, (qs, ans) in enumerate(zip(self.questions, self.answers, strict=True))
            for q, a in zip(qs, ans, strict=True)
        ]


@pytest.fixture(scope="module")
def handful(tmp_path_factory) -> Handful:
    """The tiny train fixture's split (one 3-second scene, 6 key frames, camera scale 0.1), read back
    with the project's readers, and a balanced handful of its existence questions."""
    root: Path = tmp_path_factory.mktemp("split")
    args = ["--out", str(root), "--split", "train", "--scenes", "1", "--seed", "0", "--scale", "0.1"]
    assert generate_main([*args, "--seconds", "3", "--workers", "1", "--quiet"]) == 0
    nusc = NuScenes(root, find_version(root, None))
    drivelm_path = find_drivelm(root, None)
    assert drivelm_path is not None, f"{root}: the generator wrote no DriveLM file"

    records = [  # (sample token, question, answer) of every yes/no existence question, file order
        (r.frame_token, r.item.question, r.item.answer)
        for r in iter_qa(load_drivelm(drivelm_path), ("perception",))
        if r.item.answer in (YES, NO) and parse_existence_question(r.item.question) is not None
    ]
    first_with: dict[str, dict[str, str]] = defaultdict(dict)  # question -> answer -> first sample token
    for token, question, answer in records:
        first_with[question].setdefault(answer, token)
    conflicts = [q for q, by_answer in first_with.items() if len(by_answer) == 2][:MAX_CONFLICTS]
    assert conflicts, "no existence question is asked on two samples with opposite answers; change the seed"
    chosen = [(first_with[q][a], q, a) for q in conflicts for a in (YES, NO)]
    # Top up from the same samples only: each extra sample costs an encoder pass per training step.
    tokens = {token for token, _, _ in chosen}
    for record in records:
        token, _, answer = record
        if token in tokens and record not in chosen and sum(a == answer for *_, a in chosen) < PER_ANSWER:
            chosen.append(record)

    order = [t for scene in nusc.scenes() for t in nusc.scene_samples(scene.token) if t in tokens]
    per_sample = [[(q, a) for t, q, a in chosen if t == token] for token in order]
    out = Handful(
        samples=[nusc.sample(token) for token in order],
        questions=[[q for q, _ in pairs] for pairs in per_sample],
        answers=[[a for _, a in pairs] for pairs in per_sample],
    )
    given = [a for *_, a in out.flat]
    assert given.count(YES) == given.count(NO) == PER_ANSWER and len(out.samples) >= 2
    return out


@pytest.fixture(scope="module")
def llm() -> LoadedLlm:
    return load_llm(TinySpec())


def model_config() -> ModelConfig:
    """The tiny preset's model without encoder dropout: the test is about memorising eight answers,
    and dropout's per-step noise only makes that take more steps."""
    model = tiny_preset().model
    return dataclasses.replace(model, encoder=dataclasses.replace(model.encoder, dropout=0.0))


def make_model(llm: LoadedLlm) -> BevLM:
    torch.manual_seed(SEED)
    config = model_config()
    return build_bevlm(config, llm)


def camera_batch(handful: Handful) -> CameraBatch:
    return samples_to_batch(handful.samples, model_config().encoder.image_hw)


def loss(model: BevLM, batch: CameraBatch, handful: Handful) -> torch.Tensor:
    """Mean CE over the answers, each sample's questions packed behind its one BEV prefix (as training)."""
    return model.loss(model.tokens(model.encode(batch)), handful.questions, handful.answers)


@torch.no_grad()
def answers(model: BevLM, batch: CameraBatch, handful: Handful) -> list[tuple[list[int], float, str]]:
    """Greedy (token ids, log p, text) per question, in ``handful.flat`` order."""
    with eval_mode(model):
        tokens = model.tokens(model.encode(batch))  # (samples, N, hidden)
        out = []
        for i, question, _ in handful.flat:
            reply = model.answer(tokens[i : i + 1], question, max_new_tokens=4, capture_attention=False)
            out.append((reply.token_ids, reply.logprob, reply.text))
        return out


def mistakes(model: BevLM, batch: CameraBatch, handful: Handful) -> list[tuple[str, str, str]]:
    """(question, expected, answered) of every answer that is not the expected string exactly
    (DriveLM's accuracy is exact string match)."""
    replies = answers(model, batch, handful)
    return [(q, a, text) for (_, q, a), (_, _, text) in zip(handful.flat, replies, strict=True) if text != a]


def accuracy(model: BevLM, batch: CameraBatch, handful: Handful) -> float:
    return 1.0 - len(mistakes(model, batch, handful)) / len(handful.flat)


def trainable(model: BevLM) -> list[torch.nn.Parameter]:
    """Encoder, downsampler, projector and <bev>/</bev> rows: everything but the frozen LLM."""
    return [p for module in model.trainable_modules().values() for p in module.parameters()]


@pytest.fixture(scope="module")
def trained(llm, handful) -> tuple[BevLM, float]:
    """A model trained STEPS full-batch Adam steps, and its accuracy before training."""
    model = make_model(llm)
    batch = camera_batch(handful)
    before = accuracy(model, batch, handful)
    optimizer = torch.optim.Adam(trainable(model), lr=LR)
    schedule = OptimConfig(lr=LR)  # cosine from LR down to 0, no warm-up
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, STEPS, schedule))
    model.train()
    for _ in range(STEPS):
        optimizer.zero_grad()
        loss(model, batch, handful).backward()
        optimizer.step()
        scheduler.step()
    return model, before


def test_untrained_model_answers_at_chance(trained):
    # On a balanced set an answer that carries no information scores 1/2: a constant answer exactly,
    # a fair coin per question on average, and a coin reaches 7/8 or more with p = 9/256 (3.5 %).
    # So 0.75 is the most an untrained model may score; in practice its random LLM emits neither
    # "Yes." nor "No." and scores 0.
    _, before = trained
    assert before <= 0.75


def test_llm_is_frozen_and_the_gradient_reaches_every_encoder_parameter(llm, handful):
    model = make_model(llm)
    batch = camera_batch(handful)
    params = trainable(model)
    llm_params = list(model.llm.parameters())
    assert all(not p.requires_grad for p in llm_params)
    assert {id(p) for p in params}.isdisjoint(id(p) for p in llm_params)
    model.train()
    loss(model, batch, handful).backward()
    assert [n for n, p in model.llm.named_parameters() if p.grad is not None] == []

    def without_grad() -> list[str]:
        return [
            name
            for name, p in model.encoder.named_parameters()
            if p.grad is None or not bool(p.grad.ne(0).any())
        ]

    # The BEV positional embedding only feeds the deformable attention's sampling offsets and weights,
    # whose projections start at zero (BEVFormer's init): its gradient appears after the first step.
    positional = ["row_embed", "col_embed"]
    assert set(without_grad()) <= set(positional), without_grad()
    torch.optim.Adam(params, lr=LR).step()
    model.zero_grad()
    loss(model, batch, handful).backward()
    assert without_grad() == []
    others = [*model.projector.parameters(), model.bev_markers.weight]
    assert all(p.grad is not None and bool(p.grad.ne(0).any()) for p in others)


def test_training_answers_every_question_right(trained, handful):
    model, _ = trained
    assert mistakes(model, camera_batch(handful), handful) == []


def test_trained_answers_are_deterministic(trained, handful):
    model, _ = trained
    # Images re-read from disk and re-encoded: the same token ids and bit-identical log-probabilities.
    first = answers(model, camera_batch(handful), handful)
    second = answers(model, camera_batch(handful), handful)
    assert first == second
