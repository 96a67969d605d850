"""BevLM language side: LLM backends, downsamplers, prompt/labels, splice, packing, gradients, the
BEV-prefix cache, attention capture and checkpoints. Tiny backend except the one slow SmolLM2 test."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from torch import nn

from model.bev.backbone import BackboneConfig
from model.bev.encoder import BevEncoder, BevEncoderConfig
from model.bev.inputs import CameraBatch
from model.data.geometry import BevGrid
from model.data.rig import make_rig, rig_view_sectors
from model.data.sample import CAMERA_NAMES
from model.lm.bevlm import (
    BEV_CLOSE,
    BEV_CONTEXT,
    BEV_OPEN,
    IGNORE_INDEX,
    AnswerLoss,
    AttentionCapture,
    BevLM,
    BevLmConfig,
    PreallocatedLayer,
)
from model.lm.checkpoint import (
    CheckpointError,
    LlmRef,
    load_checkpoint,
    read_checkpoint_info,
    save_checkpoint,
)
from model.lm.llm import (
    HfDirSpec,
    SmolLM2Spec,
    TinySpec,
    build_tiny_tokenizer,
    default_cache_dir,
    file_sha256,
    llm_spec_from_arg,
    load_llm,
    smollm2_gguf_path,
)
from model.lm.projector import (
    BevLayout,
    Downsample,
    MlpProjector,
    ProjectorConfig,
    TokenDownsampler,
    TokenSource,
    grid_to_tokens,
    view_groups,
)

C, BEV_HW, GRID = 8, (8, 8), (4, 4)
N = GRID[0] * GRID[1]
QUESTION = "Are there moving cars to the front left of the ego car?"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One thread: the tiny model's ops are too small to gain from a second one, and on a busy machine
    OpenMP threads spinning at barriers made these tests (SmolLM2's too) 10x slower with two."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def llm():
    return load_llm(TinySpec())


def make_model(
    llm,
    downsample: Downsample = Downsample.MAX_POOL,
    encoder: nn.Module | None = None,
    seed: int = 0,
    layout: BevLayout = BevLayout.RASTER,
):
    torch.manual_seed(seed)
    projector = ProjectorConfig(downsample, GRID)
    config = BevLmConfig(bev_channels=C, bev_hw=BEV_HW, projector=projector, bev_layout=layout)
    return BevLM(encoder, llm, config)


@pytest.fixture(scope="module")
def model(llm):
    return make_model(llm)


def bev_tokens(model: BevLM, seed: int = 1, scale: float = 20.0) -> torch.Tensor:
    """(1, N, hidden) BEV tokens large enough to sway the tiny LLM."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        return model.tokens(torch.randn(1, C, *BEV_HW, generator=g)) * scale


# ---------------------------------------------------------------------------------------------
# Backends


def test_tiny_backend_is_frozen_deterministic_and_hashed(llm):
    again = load_llm(TinySpec())
    assert again.content_hash == llm.content_hash and again.name == llm.name
    assert load_llm(TinySpec(seed=1)).content_hash != llm.content_hash
    assert not llm.model.training
    assert all(not p.requires_grad for p in llm.model.parameters())
    a, b = build_tiny_tokenizer(), build_tiny_tokenizer()
    assert a.get_vocab() == b.get_vocab()
    ids = a(QUESTION, add_special_tokens=False).input_ids
    assert a.decode(ids) == QUESTION and len(ids) < len(QUESTION) / 2  # BPE merges learned the words
    rendered = a.apply_chat_template(
        [{"role": "user", "content": "hi"}], tokenize=False, add_generation_prompt=True
    )
    assert rendered == "<|im_start|>user\nhi<|im_end|>\n<|im_start|>assistant\n"


def test_hf_directory_backend_and_spec_parsing(llm, tmp_path, monkeypatch):
    model_dir = tmp_path / "tiny-hf"
    llm.model.save_pretrained(model_dir)
    build_tiny_tokenizer().save_pretrained(model_dir)
    cache = tmp_path / "cache"
    loaded = load_llm(HfDirSpec(model_dir, cache_dir=cache))
    assert loaded.name == "tiny-hf" and all(not p.requires_grad for p in loaded.model.parameters())
    ids = torch.tensor([[5, 6, 7, 8]])
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(ids).logits, llm.model(ids).logits)
    assert (cache / "file_hashes.json").is_file()  # the weights' hash is remembered for the next start
    assert load_llm(HfDirSpec(model_dir, cache_dir=cache)).content_hash == loaded.content_hash
    assert llm_spec_from_arg("smollm2") == SmolLM2Spec() and llm_spec_from_arg("tiny") == TinySpec()
    assert llm_spec_from_arg(str(model_dir)) == HfDirSpec(model_dir)
    with pytest.raises(ValueError, match="config.json"):
        llm_spec_from_arg(str(tmp_path / "nowhere"))
    monkeypatch.setenv("BEVLM_CACHE", str(cache))
    assert default_cache_dir() == cache


# ---------------------------------------------------------------------------------------------
# Downsamplers and projector


@pytest.mark.parametrize("kind", list(Downsample))
def test_downsampler_output_shapes(kind):
    down = TokenDownsampler(kind, channels=C, bev_hw=(8, 8), token_grid=(4, 4))
    out = down(torch.randn(2, C, 8, 8))
    expected_channels = C * 4 if kind is Downsample.CONCAT else C
    assert down.out_channels == expected_channels
    assert out.shape == (2, expected_channels, 4, 4)
    n_params = sum(p.numel() for p in down.parameters())
    expected_params = {Downsample.CONV: C * C * 4 + C, Downsample.DEPTHWISE_CONV: C * 4 + C}.get(kind, 0)
    assert n_params == expected_params


def test_downsampler_semantics_and_errors():
    bev = torch.arange(16.0).reshape(1, 1, 4, 4)
    assert TokenDownsampler(Downsample.MAX_POOL, 1, (4, 4), (2, 2))(bev).flatten().tolist() == [5, 7, 13, 15]
    assert TokenDownsampler(Downsample.AVG_POOL, 1, (4, 4), (2, 2))(bev).flatten().tolist() == [
        2.5,
        4.5,
        10.5,
        12.5,
    ]
    # concat keeps every cell: the 4 channels of token (0, 0) are cells (0,0), (0,1), (1,0), (1,1)
    assert TokenDownsampler(Downsample.CONCAT, 1, (4, 4), (2, 2))(bev)[0, :, 0, 0].tolist() == [0, 1, 4, 5]
    # pooling takes non-integer factors (adaptive), the learned/concat ones refuse them
    assert TokenDownsampler(Downsample.MAX_POOL, 1, (5, 5), (2, 2))(torch.randn(1, 1, 5, 5)).shape[-2:] == (
        2,
        2,
    )
    with pytest.raises(ValueError, match="integer factor"):
        TokenDownsampler(Downsample.CONCAT, 1, (5, 5), (2, 2))
    with pytest.raises(ValueError, match="expects"):
        TokenDownsampler(Downsample.MAX_POOL, 1, (4, 4), (2, 2))(torch.randn(1, 1, 6, 6))


def test_projector_and_token_order():
    grid = torch.arange(2 * 3 * 2.0).reshape(1, 2, 3, 2)  # (B, C, h, w)
    tokens = grid_to_tokens(grid)
    assert tokens.shape == (1, 6, 2)
    assert tokens[0, 3].tolist() == grid[0, :, 1, 1].tolist()  # token i = cell (i // w, i % w)
    proj = MlpProjector(2, 16)
    assert [type(m) for m in proj.children()] == [nn.LayerNorm, nn.Linear, nn.Linear]
    assert proj(tokens).shape == (1, 6, 16)


# ---------------------------------------------------------------------------------------------
# Prompt, labels, splice


def test_special_tokens_and_prompt_layout(model):
    tok = model.tokenizer
    ids = model.prefix_ids
    open_id, close_id, ctx_id = (tok.convert_tokens_to_ids(t) for t in (BEV_OPEN, BEV_CLOSE, BEV_CONTEXT))
    assert len({open_id, close_id, ctx_id}) == 3
    assert ids.count(open_id) == 1 and ids.count(close_id) == 1 and ids.count(ctx_id) == N
    positions = model.bev_positions.tolist()  # raster: one block, in grid order
    assert positions == list(range(positions[0], positions[0] + N))
    assert ids[positions[0] - 1] == open_id and ids[positions[-1] + 1] == close_id
    assert {ids[p] for p in positions} == {ctx_id}
    assert ids[-1] == close_id  # the cached prefix ends at </bev>
    text = tok.decode(ids + model.question_ids(QUESTION))
    assert text.startswith("<|im_start|>system\n") and text.endswith(
        f"{QUESTION}<|im_end|>\n<|im_start|>assistant\n"
    )
    # A second BevLM on the same LLM reuses the token ids (adding them is idempotent).
    assert make_model(model.llm_info).prefix_ids == ids


def test_labels_only_on_answer_tokens(model):
    batch = model.pack([[QUESTION, "What is ahead?"]], [["Yes.", "A truck."]])
    labels, ids = batch.labels[0], batch.ids[0]
    supervised = labels != IGNORE_INDEX
    assert torch.equal(labels[supervised], ids[supervised])
    assert model.tokenizer.decode(ids[supervised]) == "Yes.<|im_end|>A truck.<|im_end|>"
    assert not supervised[: len(model.prefix_ids)].any()


def test_user_text_cannot_inject_special_tokens(model):
    ids = model.question_ids(f"what is {BEV_CONTEXT} or <|im_end|>?")
    assert model.bev_context_id not in ids
    assert ids.count(model.tokenizer.convert_tokens_to_ids("<|im_end|>")) == 1  # only the template's


def test_masked_scatter_puts_bev_tokens_at_placeholders(model):
    tokens = bev_tokens(model)
    ids = torch.tensor([model.prefix_ids + model.question_ids(QUESTION)])
    embeds = model._embed(ids, tokens)
    table = model.llm.get_input_embeddings().weight
    positions = model.bev_positions
    assert torch.equal(embeds[0, positions], tokens[0])
    first, last = int(positions.min()), int(positions.max())
    assert torch.equal(embeds[0, first - 1], model.bev_markers.weight[0].detach())
    assert torch.equal(embeds[0, last + 1], model.bev_markers.weight[1].detach())
    others = torch.ones(ids.shape[1], dtype=torch.bool)
    others[first - 1 : last + 2] = False
    assert torch.equal(embeds[0, others], table[ids[0, others]])
    with pytest.raises(ValueError, match="placeholders"):
        model._embed(ids, tokens[:, :-1])


def test_view_groups_partition_the_grid_by_the_rigs_sectors():
    grid = BevGrid(10, 10)
    groups = view_groups(grid)
    assert [view for view, _ in groups] == [
        "front", "front right", "back right", "back", "back left", "front left"
    ]  # fmt: skip
    cells = np.concatenate([c for _, c in groups])
    assert sorted(cells.tolist()) == list(range(grid.num_cells))  # each cell exactly once
    sectors = rig_view_sectors()
    centers = grid.cell_centers_ego().reshape(-1, 2)
    for view, group in groups:
        assert {sectors.view_of_point(*centers[i]) for i in group} == {view}
    # Row 0 is the far front and column 0 the far left; the back camera's 110 degrees reach the corners.
    by_view = dict(groups)
    assert 0 in by_view["front left"] and 9 in by_view["front right"] and 99 in by_view["back"]


def test_views_layout_puts_each_views_tokens_after_its_name(llm):
    views = make_model(llm, layout=BevLayout.VIEWS)
    raster = make_model(llm)
    tok, ids = views.tokenizer, views.prefix_ids
    assert ids.count(views.bev_context_id) == N and ids[-1] == tok.convert_tokens_to_ids(BEV_CLOSE)
    # Walk the block: each label's text, then as many placeholders as its view has cells, in order.
    positions = views.bev_positions
    for view, cells in view_groups(BevGrid(*GRID)):
        slots = positions[torch.from_numpy(cells)]  # where this view's cells sit, in grid order
        assert torch.equal(slots, torch.arange(int(slots[0]), int(slots[0]) + len(cells)))
        before = tok.decode(ids[int(slots[0]) - 8 : int(slots[0])])
        assert before.endswith(f"{view}:") and ids[int(slots[0]) - 1] != views.bev_context_id
    # The same BEV tokens reach the same cells: read back through bev_positions they are in grid order.
    tokens = bev_tokens(raster)
    seq = torch.tensor([ids + views.question_ids(QUESTION)])
    assert torch.equal(views._embed(seq, tokens)[0, positions], tokens[0])
    # Answering on the cached prefix and from the tokens agree, and the captured attention is the
    # scored sequence's attention read in grid order.
    a = views.answer(tokens, QUESTION, max_new_tokens=4)
    b = views.answer(views.prefill(tokens), QUESTION, max_new_tokens=4)
    assert a.token_ids == b.token_ids
    torch.testing.assert_close(a.attention, b.attention, atol=1e-5, rtol=1e-4)
    with torch.no_grad():
        scored = views.score_answer(tokens, QUESTION, a.token_ids, output_attentions=True)
    for layer, attn in enumerate(scored.attentions):  # (1, heads, L, L)
        expected = attn[0][:, scored.query_positions][..., positions]  # (heads, T, N)
        torch.testing.assert_close(
            a.attention[:, layer].flatten(-2), expected.transpose(0, 1), atol=1e-5, rtol=1e-4
        )


def test_views_layout_needs_bev_tokens(llm):
    config = BevLmConfig(bev_channels=C, tokens=TokenSource.IMAGE, bev_layout=BevLayout.VIEWS)
    with pytest.raises(ValueError, match="raster"):
        BevLM(None, llm, config)


# ---------------------------------------------------------------------------------------------
# Loss, packing, gradients


def test_packed_loss_equals_separate_losses(model):
    tokens = bev_tokens(model, scale=1.0)
    qa = [
        (QUESTION, "Yes."),
        ("What is the future state of the car?", "The car is going straight."),
        ("Stop?", "No."),
    ]
    count = [len(model.answer_ids(a)) for _, a in qa]
    with torch.no_grad():
        separate = [float(model.loss(tokens, [q], [a])) for q, a in qa]
        packed = float(model.loss(tokens, [[q for q, _ in qa]], [[a for _, a in qa]]))
        # a batch of two samples with different lengths (padding) gives the same token mean
        batched = float(
            model.loss(
                tokens.expand(2, -1, -1), [[qa[0][0], qa[1][0]], qa[2][0]], [[qa[0][1], qa[1][1]], qa[2][1]]
            )
        )
    expected = sum(l * n for l, n in zip(separate, count, strict=True)) / sum(count)
    assert packed == pytest.approx(expected, rel=1e-5)
    assert batched == pytest.approx(expected, rel=1e-5)
    # Per QA: each question weighs the same, however many tokens its answer has.
    with torch.no_grad():
        per_qa = float(model.loss(tokens, [[q for q, _ in qa]], [[a for _, a in qa]], AnswerLoss.PER_QA))
        per_qa_batched = float(
            model.loss(
                tokens.expand(2, -1, -1),
                [[qa[0][0], qa[1][0]], qa[2][0]],
                [[qa[0][1], qa[1][1]], qa[2][1]],
                AnswerLoss.PER_QA,
            )
        )
    assert per_qa == pytest.approx(sum(separate) / len(separate), rel=1e-5)
    assert per_qa_batched == pytest.approx(per_qa, rel=1e-5)
    assert per_qa != pytest.approx(packed, rel=1e-3)  # the long answer no longer dominates


class ToyEncoder(nn.Module):
    """Stands in for the BEV encoder: a (B, 3, 8, 8) 'image' tensor -> (B, C, 8, 8)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, C, 3, padding=1)

    def forward(self, batch: torch.Tensor) -> torch.Tensor:
        return self.conv(batch)


def test_gradients_reach_encoder_through_frozen_llm(llm):
    model = make_model(llm, Downsample.CONV, encoder=ToyEncoder())
    batch = torch.randn(2, 3, *BEV_HW)
    loss = model.loss(
        model.tokens(model.encode(batch)), [QUESTION, [QUESTION, "Why?"]], ["Yes.", ["No.", "Because."]]
    )
    loss.backward()
    for name, module in model.trainable_modules().items():
        grads = [p.grad for p in module.parameters()]
        assert grads and all(g is not None and g.abs().sum() > 0 for g in grads), name
    assert all(p.grad is None for p in model.llm.parameters())
    assert set(model.trainable_modules()) == {"encoder", "downsampler", "projector", "bev_markers"}
    model.train()
    assert model.projector.training and not model.llm.training


def test_gradients_reach_the_real_bev_encoder(llm):
    """The project's BevEncoder (tiny sizes) on six random images with the demo rig's calibration."""
    torch.manual_seed(0)
    backbone = BackboneConfig(
        stem_channels=8, stage_channels=(8, 8, 16, 16), fpn_stages=(2, 3), fpn_channels=16, norm_groups=4
    )
    config = BevEncoderConfig(
        grid=BevGrid(rows=8, cols=8), embed_dim=16, num_layers=1, num_heads=2, num_z_anchors=2,
        sca_points_per_anchor=1, tsa_points=2, ffn_dim=32, dropout=0.0, image_hw=(32, 64), backbone=backbone,
    )  # fmt: skip
    encoder = BevEncoder(config)
    model = BevLM(encoder, llm, BevLmConfig(16, (8, 8), ProjectorConfig(token_grid=GRID)))
    rig, (h, w) = make_rig(0.05), config.image_hw
    K = np.stack([np.diag([w / rig[n].width, h / rig[n].height, 1.0]) @ rig[n].K for n in CAMERA_NAMES])
    T = np.stack([rig[n].T_ego_from_cam for n in CAMERA_NAMES])
    batch = CameraBatch(
        torch.randn(1, 6, 3, h, w), torch.tensor(K).float()[None], torch.tensor(T).float()[None]
    )
    model.loss(model.tokens(model.encode(batch)), [QUESTION], ["Yes."]).backward()
    # Every backbone weight and the BEV queries learn from the LLM's loss. (The positional embeddings
    # start with zero gradient: BEVFormer initialises the offset/weight layers that read them to zero.)
    for name, p in [*encoder.backbone.named_parameters(), ("bev_queries", encoder.bev_queries)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in model.llm.parameters())


def test_projector_learns_yes_no_through_frozen_llm(llm):
    """Overfit: a bright cell in the left half means "Yes.", in the right half "No."."""
    model = make_model(llm, seed=3)
    g = torch.Generator().manual_seed(0)
    bevs, answers = [], []
    for i in range(8):
        bev = torch.randn(C, *BEV_HW, generator=g) * 0.1
        col = int(torch.randint(0, 4, (), generator=g)) + (0 if i % 2 == 0 else 4)
        bev[:, int(torch.randint(0, 8, (), generator=g)), col] += 3.0
        bevs.append(bev)
        answers.append("Yes." if i % 2 == 0 else "No.")
    bevs = torch.stack(bevs)
    question = "Is there a car to the left?"
    params = [p for m in model.trainable_modules().values() for p in m.parameters()]
    optimizer = torch.optim.Adam(params, lr=1e-2)

    def accuracy() -> float:
        with torch.no_grad():
            tokens = model.tokens(bevs)
            return (
                sum(model.answer(tokens[i : i + 1], question, 4, False).text == answers[i] for i in range(8))
                / 8
            )

    before = accuracy()
    for _ in range(40):
        optimizer.zero_grad()
        model.loss(model.tokens(bevs), [question] * 8, answers).backward()
        optimizer.step()
    assert before <= 0.5 and accuracy() == 1.0


# ---------------------------------------------------------------------------------------------
# Inference, cache, attention


def test_cache_equivalence_and_prefix_not_mutated(model):
    tokens = bev_tokens(model)
    prefix = model.prefill(tokens)
    snapshot = [(k.clone(), v.clone()) for k, v in prefix.layers]
    questions = [QUESTION, "What is the future state of the car?"]
    cached = [model.answer(prefix, q, max_new_tokens=12) for q in questions]
    fresh = [model.answer(tokens, q, max_new_tokens=12) for q in questions]
    for a, b in zip(cached, fresh, strict=True):
        assert a.token_ids == b.token_ids and a.text == b.text and len(a.token_ids) > 0
        assert a.logprob == pytest.approx(b.logprob, abs=1e-4)
        torch.testing.assert_close(a.attention, b.attention, atol=1e-5, rtol=1e-4)
    for (k, v), (k0, v0) in zip(prefix.layers, snapshot, strict=True):
        assert torch.equal(k, k0) and torch.equal(v, v0)
    again = model.answer(prefix, questions[0], max_new_tokens=12)  # the prefix serves any number of questions
    assert again.token_ids == cached[0].token_ids and torch.equal(again.attention, cached[0].attention)
    with pytest.raises(ValueError, match="another BevLM"):
        make_model(model.llm_info).answer(prefix, QUESTION)


def test_answer_is_greedy_and_consistent_with_scoring(model):
    tokens = bev_tokens(model, seed=2)
    a = model.answer(tokens, QUESTION, max_new_tokens=6)
    assert a.token_ids == model.answer(tokens, QUESTION, max_new_tokens=6).token_ids
    assert len(a.token_ids) <= 6 and len(a.tokens) == len(a.token_ids)
    assert (
        a.attention.shape == (len(a.token_ids), model.num_layers, 4, *GRID)
        and a.attention.dtype == torch.float32
    )
    with torch.no_grad():
        scored = model.score_answer(tokens, QUESTION, a.token_ids)
    assert float(scored.logprobs.sum()) == pytest.approx(a.logprob, abs=1e-4)
    assert model.answer(tokens, QUESTION, max_new_tokens=6, capture_attention=False).attention is None
    forced = model.answer(tokens, QUESTION, max_new_tokens=40, min_new_tokens=40, capture_attention=False)
    assert len(forced.token_ids) == 40 and not forced.finished


def test_preallocated_kv_layer_matches_concatenation():
    layer = PreallocatedLayer(reserve=2)
    chunks = [torch.randn(1, 2, n, 4) for n in (3, 1, 1, 4, 1)]  # outgrows the reserve twice
    for i, chunk in enumerate(chunks):
        keys, values = layer.update(chunk, -chunk)
        expected = torch.cat(chunks[: i + 1], dim=-2)
        assert torch.equal(keys, expected) and torch.equal(values, -expected)
        assert layer.get_seq_length() == expected.shape[-2]
    layer.crop(-3)
    assert torch.equal(layer.keys, torch.cat(chunks, dim=-2)[..., :7, :])
    assert torch.equal(layer.update(chunks[1], chunks[1])[0][..., 7:, :], chunks[1])


def test_captured_attention_rows_sum_to_one_and_match_hf_eager(model):
    tokens = bev_tokens(model, seed=4)
    ids = torch.tensor([model.prefix_ids + model.question_ids(QUESTION)])
    embeds = model._embed(ids, tokens)
    capture = AttentionCapture(model.num_layers, slice(None))  # every key
    with torch.no_grad():
        model.llm.model(inputs_embeds=embeds, bev_capture=capture)
    rows = capture.stacked()[0]  # (layers, heads, L)
    torch.testing.assert_close(rows.sum(-1), torch.ones(rows.shape[:2]))

    # Reference: Hugging Face's own eager attention on an identical copy of the LLM.
    reference = load_llm(TinySpec()).model
    reference.set_attn_implementation("eager")
    a = model.answer(tokens, QUESTION, max_new_tokens=5)
    seq = torch.tensor([model.prefix_ids + model.question_ids(QUESTION) + a.token_ids])
    with torch.no_grad():
        full = reference.model(inputs_embeds=model._embed(seq, tokens), output_attentions=True).attentions
        ours = model.score_answer(tokens, QUESTION, a.token_ids, output_attentions=True)
    queries = ours.query_positions
    for layer, (hf, mine) in enumerate(zip(full, ours.attentions, strict=True)):  # (1, heads, L, L)
        torch.testing.assert_close(mine, hf, atol=1e-5, rtol=1e-4)
        expected = hf[0][:, queries][..., model.bev_positions]  # (heads, T, N)
        got = a.attention[:, layer].flatten(-2)  # (T, heads, N)
        torch.testing.assert_close(got, expected.transpose(0, 1), atol=1e-5, rtol=1e-4)


# ---------------------------------------------------------------------------------------------
# Checkpoints


def _randomize(modules):
    with torch.no_grad():
        for m in modules.values():
            for p in m.parameters():
                p.normal_()


def test_checkpoint_round_trip(llm, tmp_path):
    src = make_model(llm, Downsample.DEPTHWISE_CONV, encoder=ToyEncoder())
    _randomize(src.trainable_modules())
    path = save_checkpoint(tmp_path / "ckpt", src.trainable_modules(), config=src.config, llm=llm)
    save_checkpoint(path, src.trainable_modules(), config=src.config, llm=llm)  # replacing works
    dst = make_model(llm, Downsample.DEPTHWISE_CONV, encoder=ToyEncoder(), seed=5)
    info = load_checkpoint(path, dst.trainable_modules(), llm=llm)
    assert info.llm == LlmRef(llm.name, llm.content_hash)
    assert info.config["projector"] == {"downsample": "depthwise_conv", "token_grid": [4, 4]}
    for name, module in src.trainable_modules().items():
        other = dst.trainable_modules()[name].state_dict()
        for k, v in module.state_dict().items():
            assert torch.equal(v, other[k]), f"{name}.{k}"
    assert read_checkpoint_info(path / "model.safetensors").modules == info.modules
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temp dirs left behind


def test_checkpoint_mismatch_is_a_clear_error(llm, tmp_path):
    src = make_model(llm, Downsample.CONV)
    path = save_checkpoint(tmp_path / "ckpt", src.trainable_modules(), config=src.config, llm=llm)
    other = make_model(llm, Downsample.MAX_POOL)  # no conv weights in the downsampler
    with pytest.raises(
        CheckpointError, match=r"unexpected \(2\): downsampler.conv.bias, downsampler.conv.weight"
    ):
        load_checkpoint(path, other.trainable_modules(), llm=llm)
    bigger = BevLM(
        None,
        llm,
        BevLmConfig(bev_channels=2 * C, bev_hw=BEV_HW, projector=ProjectorConfig(Downsample.CONV, GRID)),
    )
    with pytest.raises(
        CheckpointError,
        match=r"shape mismatch .*projector.fc1.weight: checkpoint \(64, 8\) vs model \(64, 16\)",
    ):
        load_checkpoint(path, bigger.trainable_modules(), llm=llm)
    with pytest.raises(CheckpointError, match="trained with LLM"):
        load_checkpoint(path, src.trainable_modules(), llm=load_llm(TinySpec(seed=7)))
    with pytest.raises(CheckpointError, match="holds modules"):
        load_checkpoint(path, {"projector": src.projector}, llm=llm)
    before = {k: v.clone() for k, v in other.projector.state_dict().items()}
    with pytest.raises(CheckpointError):
        load_checkpoint(path, other.trainable_modules())
    assert all(torch.equal(v, other.projector.state_dict()[k]) for k, v in before.items())  # untouched


def test_checkpoint_refuses_pickle(llm, tmp_path):
    src = make_model(llm)
    pt = tmp_path / "model.pt"
    torch.save(src.projector.state_dict(), pt)
    with pytest.raises(CheckpointError, match="refusing to load"):
        load_checkpoint(pt, src.trainable_modules())
    path = save_checkpoint(tmp_path / "ckpt", src.trainable_modules(), llm=llm)
    (path / "model.safetensors").write_bytes(pickle.dumps({"a": 1}))  # a swapped-in pickle
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(path, src.trainable_modules())


# ---------------------------------------------------------------------------------------------
# The real model


@pytest.mark.slow
def test_smollm2_answers_with_bev_prefix_and_cache_equivalence():
    llm = load_llm(SmolLM2Spec())
    assert llm.model.config.num_hidden_layers == 30 and llm.hidden_size == 576
    assert llm.content_hash == file_sha256(smollm2_gguf_path())  # the weights' source file
    torch.manual_seed(0)
    model = BevLM(
        None,
        llm,
        BevLmConfig(bev_channels=32, bev_hw=(10, 10), projector=ProjectorConfig(token_grid=(10, 10))),
    )
    with torch.no_grad():
        tokens = model.tokens(torch.randn(1, 32, 10, 10))
    question = "What is the capital of France?"
    prefix = model.prefill(tokens)
    cached = model.answer(prefix, question, max_new_tokens=12)
    fresh = model.answer(tokens, question, max_new_tokens=12)
    assert cached.token_ids == fresh.token_ids
    assert "Paris" in cached.text
    assert cached.attention.shape == (len(cached.token_ids), 30, 9, 10, 10)
    torch.testing.assert_close(cached.attention, fresh.attention, atol=1e-4, rtol=1e-3)


def test_hf_directory_with_pickled_weights_is_refused_unread(llm, tmp_path):
    """``*.bin`` weights are pickles: a directory holding only those is refused before anything loads."""
    model_dir = tmp_path / "pickled-hf"
    llm.model.save_pretrained(model_dir)
    build_tiny_tokenizer().save_pretrained(model_dir)
    # Where a pickled checkpoint would sit; its bytes never matter because it is not opened.
    (model_dir / "model.safetensors").rename(model_dir / "pytorch_model.bin")
    with pytest.raises(FileNotFoundError, match=r"no \*\.safetensors weight files .*refused"):
        load_llm(HfDirSpec(model_dir, cache_dir=tmp_path / "cache"))
