"""TabularMDP: validation at the boundary, the sparse products against dense ones."""

import pytest
import torch

from rewardgp.irl.mdp import TabularMDP, random_mdp


def _dense_random(generator, states=6, actions=3):
    p = torch.rand(states, actions, states, generator=generator, dtype=torch.float64)
    p = p * (torch.rand(p.shape, generator=generator) < 0.5)
    p[..., 0] += 1e-3  # every row reaches state 0
    return p / p.sum(-1, keepdim=True)


def test_from_dense_round_trips(generator):
    p = _dense_random(generator)
    mdp = TabularMDP.from_dense(p, discount=0.9)
    torch.testing.assert_close(mdp.dense(), p)
    torch.testing.assert_close(mdp.initial, torch.full((6,), 1 / 6, dtype=torch.float64))


def test_expected_and_pushforward_match_dense_products(generator):
    p = _dense_random(generator)
    mdp = TabularMDP.from_dense(p, discount=0.9)
    values = torch.randn(4, 2, 6, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(mdp.expected(values), torch.einsum("sat,bct->bcsa", p, values))
    torch.testing.assert_close(mdp.expected(values[0, 0]), p @ values[0, 0])
    weights = torch.rand(4, 6, 3, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(mdp.pushforward(weights), torch.einsum("sat,bsa->bt", p, weights))
    torch.testing.assert_close(mdp.pushforward(weights[0]), torch.einsum("sat,sa->t", p, weights[0]))


def test_sparse_products_gradcheck(generator):
    mdp = TabularMDP.from_dense(_dense_random(generator), discount=0.9)
    values = torch.randn(2, 6, generator=generator, dtype=torch.float64, requires_grad=True)
    weights = torch.rand(2, 6, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(mdp.expected, (values,))
    assert torch.autograd.gradcheck(mdp.pushforward, (weights,))
    assert torch.autograd.gradgradcheck(mdp.expected, (values,))


def test_repeated_successors_add_up():
    successors = torch.tensor([[[0, 0, 1]], [[1, 1, 1]]])
    probabilities = torch.tensor([[[0.25, 0.25, 0.5]], [[0.2, 0.3, 0.5]]], dtype=torch.float64)
    mdp = TabularMDP(successors, probabilities, 0.5)
    torch.testing.assert_close(mdp.dense()[:, 0], torch.tensor([[0.5, 0.5], [0.0, 1.0]], dtype=torch.float64))


def test_random_mdp_has_distinct_successors_and_stochastic_rows(generator):
    mdp = random_mdp(50, 4, branch_factor=5, generator=generator)
    assert mdp.successors.shape == (50, 4, 5)
    torch.testing.assert_close(mdp.probabilities.sum(-1), torch.ones(50, 4, dtype=torch.float64))
    used = mdp.probabilities > 0
    counts = used.sum(-1)
    assert counts.min() >= 1 and counts.max() <= 5 and len(counts.unique()) > 1
    for s in range(50):
        for a in range(4):
            chosen = mdp.successors[s, a][used[s, a]]
            assert chosen.unique().numel() == chosen.numel()


def test_sample_next_follows_probabilities():
    successors = torch.tensor([[[0, 1]], [[1, 0]]])
    probabilities = torch.tensor([[[0.25, 0.75]], [[1.0, 0.0]]], dtype=torch.float64)
    mdp = TabularMDP(successors, probabilities, 0.9)
    g = torch.Generator().manual_seed(1)
    states = torch.zeros(20000, dtype=torch.long)
    nxt = mdp.sample_next(states, torch.zeros_like(states), generator=g)
    assert abs(nxt.double().mean().item() - 0.75) < 0.02
    assert (mdp.sample_next(torch.ones(100, dtype=torch.long), torch.zeros(100, dtype=torch.long)) == 1).all()


def _pair():
    successors = torch.tensor([[[0, 1], [1, 0]], [[1, 1], [0, 1]]])
    probabilities = torch.tensor([[[0.5, 0.5], [1.0, 0.0]], [[0.5, 0.5], [0.3, 0.7]]], dtype=torch.float64)
    return successors, probabilities


def test_rows_not_summing_to_one_name_the_pair():
    successors, probabilities = _pair()
    probabilities[1, 0, 0] = 0.4
    with pytest.raises(ValueError, match=r"\(state 1, action 0\) sums to 0.9"):
        TabularMDP(successors, probabilities, 0.9)


def test_negative_probability_names_the_entry():
    successors, probabilities = _pair()
    probabilities[0, 1] = torch.tensor([1.5, -0.5], dtype=torch.float64)
    with pytest.raises(ValueError, match=r"non-negative.*state 0, action 1, entry 1"):
        TabularMDP(successors, probabilities, 0.9)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda s, p: (s.float(), p, 0.9, None), "integer tensor"),
        (lambda s, p: (s.clone().fill_(2), p, 0.9, None), r"successors must be states in \[0, 2\)"),
        (lambda s, p: (s, p, 1.5, None), "discount must lie in"),
        (lambda s, p: (s[:, :1], p, 0.9, None), "same shape"),
        (lambda s, p: (s, p, 0.9, torch.tensor([0.7, 0.7], dtype=torch.float64)), "initial must sum to 1"),
        (lambda s, p: (s, p, 0.9, torch.tensor([1.0], dtype=torch.float64)), "one per state"),
        (lambda s, p: (s, p.clone().fill_(float("nan")), 0.9, None), "finite"),
    ],
)
def test_bad_input_is_refused_clearly(change, message):
    with pytest.raises(ValueError, match=message):
        TabularMDP(*change(*_pair()))


def test_forward_rows_are_padded_to_one_length_without_changing_the_products(generator):
    # Pairs reach 1..5 states (and one pair repeats a successor): the forward CSR matrix pads
    # its rows with explicit zeros to one length, which must change no product.
    mdp = random_mdp(40, 3, branch_factor=5, generator=generator)
    successors = mdp.successors.clone()
    successors[0, 0] = successors[0, 0, 0]
    mdp = TabularMDP(successors, mdp.probabilities, 0.9)
    lengths = mdp._forward.crow_indices().diff()
    assert (lengths == lengths[0]).all() and int(lengths[0]) == 5
    p = mdp.dense()
    assert int((p > 0).sum(-1).min()) == 1
    values = torch.randn(40, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(mdp.expected(values), p @ values)
    weights = torch.rand(40, 3, generator=generator, dtype=torch.float64)
    torch.testing.assert_close(mdp.pushforward(weights), torch.einsum("sat,sa->t", p, weights))
