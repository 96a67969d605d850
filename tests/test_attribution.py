"""Attribution maps (raw attention, rollout, relevancy, token activation map), their carry-back to the
BEV grid, and the faithfulness score, on hand-computed cases and the tiny backend."""

from __future__ import annotations

import pytest
import torch

from model.lm.attribution import (
    Knockout,
    MapMethod,
    _remove_interference,
    answer_map,
    faithfulness,
    rank_gaussian_filter,
    raw_attention,
    relevancy,
    relevancy_rows,
    rollout,
    rollout_rows,
    sink_cells,
    token_activation_map,
)
from model.lm.bevlm import Answer, BevLM, BevLmConfig
from model.lm.llm import TinySpec, load_llm
from model.lm.projector import Downsample, ProjectorConfig, TokenDownsampler

C, BEV_HW, GRID = 8, (8, 8), (4, 4)
N = GRID[0] * GRID[1]
QUESTION = "What are objects to the front of the ego car?"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The tiny model's ops are too small to gain from a second thread; on a busy machine they lose."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return BevLM(None, load_llm(TinySpec()), BevLmConfig(C, BEV_HW, ProjectorConfig(token_grid=GRID)))


@pytest.fixture(scope="module")
def sample(model):
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        tokens = model.tokens(torch.randn(1, C, *BEV_HW, generator=g)) * 20
    answer = model.answer(tokens, QUESTION, max_new_tokens=6)
    assert len(answer.token_ids) >= 2
    return tokens, answer


def test_rollout_hand_computed():
    A1 = torch.tensor([[1.0, 0, 0], [0.5, 0.5, 0], [0.5, 0.25, 0.25]])
    A2 = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0.5, 0.5]])
    # Ã = A/2 + I/2;  Ã2 · Ã1, by hand:
    # Ã1 = [[1, 0, 0], [.25, .75, 0], [.25, .125, .625]],  Ã2 = [[1, 0, 0], [0, 1, 0], [0, .25, .75]]
    # row 2 = .25 * Ã1[1] + .75 * Ã1[2] = [.25, .28125, .46875]
    expected = torch.tensor([[1.0, 0, 0], [0.25, 0.75, 0], [0.25, 0.28125, 0.46875]])
    torch.testing.assert_close(rollout_rows([A1, A2], torch.arange(3)), expected)
    torch.testing.assert_close(rollout_rows([A1, A2], torch.tensor([2])), expected[2:])


def test_relevancy_recursion_hand_computed():
    B1 = torch.tensor([[0.0, 0], [0.5, 0]])
    B2 = torch.tensor([[0.0, 0], [1.0, 2.0]])
    # R = (I + B2)(I + B1) = [[1, 0], [1, 3]] @ [[1, 0], [.5, 1]] = [[1, 0], [2.5, 3]]
    torch.testing.assert_close(
        relevancy_rows([B1, B2], torch.arange(2)), torch.tensor([[1.0, 0], [2.5, 3.0]])
    )


def _synthetic_answer(attention: torch.Tensor) -> Answer:
    T = attention.shape[0]
    return Answer(
        text="x", tokens=["x"] * T, token_ids=[1] * T, attention=attention, logprob=0.0, finished=True
    )


def test_raw_attention_selects_layers_heads_and_masks_sinks():
    T, L, H = 2, 3, 4
    base = 0.1 / N
    att = torch.full((T, L, H, *GRID), base)  # 10 % of every row spread evenly over BEV
    att[..., 3, 3] += 0.7  # a sink: cell (3, 3) takes 70 % in every layer and head
    att[:, 2, 1, 0, 2] += 0.2  # a real hit: layer 2, head 1 looks at cell (0, 2)
    result = raw_attention(_synthetic_answer(att), layers=range(2, 3), heads=[1])
    assert result.masked.nonzero().tolist() == [[3, 3]]
    assert result.per_token.shape == (T, *GRID) and result.whole.shape == GRID
    assert result.whole[0, 2] == 1.0 and result.whole[3, 3] == 0.0
    assert float(result.whole[0, 0]) == pytest.approx(base / (base + 0.2))
    assert result.per_token_bev_share.tolist() == pytest.approx([1.0, 1.0])  # 0.1 + 0.7 + 0.2
    assert result.whole_bev_share == pytest.approx(1.0)
    everywhere = raw_attention(_synthetic_answer(att))  # the hit is 1 of 12 heads: faint in the mean
    assert everywhere.whole[0, 2] == 1.0
    assert float(everywhere.whole[0, 0]) == pytest.approx(base / (base + 0.2 / 12))
    unmasked = raw_attention(_synthetic_answer(att), mask_sinks=False)
    assert unmasked.whole[3, 3] == 1.0 and not unmasked.masked.any()
    with pytest.raises(ValueError, match="outside"):
        raw_attention(_synthetic_answer(att), layers=range(3, 5))
    assert not sink_cells(torch.full((1, L, H, *GRID), 1.0 / N)).any()


def test_raw_attention_on_model(model, sample):
    _, answer = sample
    result = raw_attention(answer)
    T = len(answer.token_ids)
    assert result.per_token.shape == (T, *GRID)
    assert float(result.per_token.min()) >= 0 and result.per_token.flatten(1).amax(
        1
    ).tolist() == pytest.approx([1.0] * T)
    assert 0 < result.whole_bev_share <= 1


def test_rollout_on_model_matches_the_full_product(model, sample):
    tokens, answer = sample
    result = rollout(model, tokens, QUESTION, answer)
    T = len(answer.token_ids)
    assert result.per_token.shape == (T, *GRID) and result.whole.shape == GRID
    assert float(result.whole.max()) == pytest.approx(1.0)
    with torch.no_grad():
        scored = model.score_answer(tokens, QUESTION, answer.token_ids, output_attentions=True)
    mats = [0.5 * a[0].mean(0) + 0.5 * torch.eye(a.shape[-1]) for a in scored.attentions]
    product = torch.linalg.multi_dot(mats[::-1]) if len(mats) > 2 else mats[1] @ mats[0]
    rows = product[scored.query_positions]  # (T, L); rollout rows sum to 1
    torch.testing.assert_close(rows.sum(-1), torch.ones(T))
    bev = rows[:, model.bev_positions]
    torch.testing.assert_close(result.per_token_bev_share, bev.sum(-1), atol=1e-5, rtol=1e-4)
    expected = bev.reshape(T, *GRID) / bev.amax(-1).reshape(T, 1, 1)
    torch.testing.assert_close(result.per_token, expected, atol=1e-5, rtol=1e-4)


def test_relevancy_on_model(model, sample):
    tokens, answer = sample
    whole_only = relevancy(model, tokens, QUESTION, answer)
    assert whole_only.per_token is None and whole_only.whole.shape == GRID
    assert float(whole_only.whole.max()) == pytest.approx(1.0) and float(whole_only.whole.min()) >= 0
    assert 0 < whole_only.whole_bev_share < 1  # the identity term keeps some relevance on the query itself
    per_token = relevancy(model, tokens, QUESTION, answer, per_token=True)
    assert per_token.per_token.shape == (len(answer.token_ids), *GRID)
    torch.testing.assert_close(per_token.whole, whole_only.whole)
    assert all(p.grad is None for p in model.llm.parameters())


def _leave_one_out_drops(model: BevLM, tokens: torch.Tensor, answer_ids: list[int]) -> torch.Tensor:
    """(h, w) drop in log p(answer) when each single cell is replaced by the mean token: the oracle map."""
    variants = [tokens[0]]
    for i in range(N):
        knocked = tokens[0].clone()
        knocked[i] = tokens[0].mean(0)
        variants.append(knocked)
    with torch.no_grad():
        logp = model.score_answer(torch.stack(variants), QUESTION, answer_ids).logprobs.sum(-1)
    return (logp[0] - logp[1:]).reshape(GRID)


def test_faithfulness_sign_on_constructed_maps(model, sample):
    tokens, answer = sample
    oracle = _leave_one_out_drops(model, tokens, answer.token_ids)
    good = faithfulness(model, tokens, QUESTION, answer.token_ids, oracle, top_percent=25, random_draws=6)
    bad = faithfulness(model, tokens, QUESTION, answer.token_ids, -oracle, top_percent=25, random_draws=6)
    assert good.num_knocked_out == 4 and len(good.random_drops) == 6 and good.knockout is Knockout.MEAN
    assert good.score > 0 > bad.score
    assert good.base_logprob == pytest.approx(answer.logprob, abs=1e-4)
    assert good.random_drops == bad.random_drops  # same seed, same random draws
    again = faithfulness(model, tokens, QUESTION, answer.token_ids, oracle, top_percent=25, random_draws=6)
    assert again == good
    zero = faithfulness(model, tokens, QUESTION, answer.token_ids, oracle, knockout=Knockout.ZERO, seed=3)
    assert zero.num_knocked_out == 2 and zero.knockout is Knockout.ZERO  # 10 % of 16 cells, rounded
    with pytest.raises(ValueError, match="token grid"):
        faithfulness(model, tokens, QUESTION, answer.token_ids, oracle[:2])


def test_rank_gaussian_filter_removes_a_spike_and_keeps_a_blob():
    heat = torch.zeros(7, 7)
    heat[1, 1] = 1.0  # a lone spike
    heat[4:7, 4:7] = 0.8  # a coherent 3x3 blob
    out = rank_gaussian_filter(heat)
    assert out[1, 1] < 0.2  # the spike is the top rank of its window: little weight
    assert out[5, 5] == pytest.approx(0.8)  # a constant window keeps its value
    assert int(out.argmax()) == 5 * 7 + 5
    assert torch.equal(rank_gaussian_filter(torch.zeros(3, 3)), torch.zeros(3, 3))


def test_interference_removal_is_the_least_squares_residual():
    context = torch.tensor([[1.0, 1.0, 0.0, 0.0]])
    target = torch.tensor([2.0, 2.0, 0.0, 1.0])  # twice the context, plus its own cell 3
    cleaned = _remove_interference(target, context, torch.tensor([1.0]))
    torch.testing.assert_close(cleaned, torch.tensor([0.0, 0.0, 0.0, 1.0]))
    # no context, or context that activates nothing: the map stays
    torch.testing.assert_close(_remove_interference(target, context[:0], torch.zeros(0)), target)
    torch.testing.assert_close(_remove_interference(target, context, torch.zeros(1)), target)


def test_token_activation_map_reads_the_lm_head(model, sample):
    tokens, answer = sample
    tam = token_activation_map(model, tokens, QUESTION, answer)
    T = len(answer.token_ids)
    assert tam.per_token.shape == (T, *GRID) and tam.whole.shape == GRID
    assert float(tam.whole.max()) == pytest.approx(1.0) and float(tam.whole.min()) >= 0
    assert 0.0 <= tam.whole_bev_share <= 1.0
    assert answer_map(MapMethod.TAM, model, tokens, QUESTION, answer).whole.shape == GRID


def test_carry_back_max_pool_goes_to_the_winning_cells():
    down = TokenDownsampler(Downsample.MAX_POOL, 2, (4, 4), (2, 2))
    bev = torch.zeros(1, 2, 4, 4)
    bev[0, 0, 0, 1] = 5.0  # window (0, 0): both channels peak at cell (0, 1) ...
    bev[0, 1, 0, 1] = 3.0
    bev[0, 0, 3, 3] = 1.0  # ... window (1, 1): one channel at (3, 3), the other at (2, 2)
    bev[0, 1, 2, 2] = 1.0
    token_map = torch.tensor([[1.0, 0.0], [0.0, 0.5]])
    hi = down.carry_back(token_map, down.cell_weights(bev))
    assert hi.shape == (4, 4)
    assert hi[0, 1] == 1.0 and hi[0, 0] == 0.0 and hi[1, 1] == 0.0  # the winner keeps the value
    assert hi[3, 3] == 0.5 and hi[2, 2] == 0.5  # a tie shares the top
    assert int(hi.argmax()) == 1  # the peak stays in the peak token's window
    avg_down = TokenDownsampler(Downsample.AVG_POOL, 2, (4, 4), (2, 2))
    avg = avg_down.carry_back(token_map, avg_down.cell_weights(bev))
    torch.testing.assert_close(avg[:2, :2], torch.ones(2, 2))  # spread evenly
    with pytest.raises(ValueError, match="carry_back needs"):
        down.carry_back(torch.zeros(3, 3), down.cell_weights(bev))
