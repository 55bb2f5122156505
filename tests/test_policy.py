from __future__ import annotations

import pytest
import torch
from torch import Tensor

from bayes_policy_search.policy import MLPPolicy, PopulationPolicy
from bayes_policy_search.user_policy import check_policy

S, A, K = 3, 2, 4


def make_policy(belief_dim: int = 0, seed: int = 0, **kwargs) -> MLPPolicy:
    gen = torch.Generator().manual_seed(seed)
    return MLPPolicy(
        S,
        A,
        action_low=[-2.0, -1.0],
        action_high=[2.0, 3.0],
        belief_dim=belief_dim,
        generator=gen,
        **kwargs,
    )


def randn(*shape: int, seed: int = 1) -> Tensor:
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_layout_and_num_params():
    pol = make_policy(belief_dim=K, hidden=(8, 5))
    assert pol.num_params == (S + K) * 8 + 8 + 8 * 5 + 5 + 5 * A + A
    theta = pol.get_flat()
    assert theta.shape == (pol.num_params,)
    # documented order: first layer's weight (out, in) row-major, then its bias, ...
    assert torch.equal(theta[: 8 * (S + K)], pol.weights[0].detach().reshape(-1))
    assert torch.equal(theta[8 * (S + K) : 8 * (S + K) + 8], pol.biases[0].detach())
    assert isinstance(pol, PopulationPolicy)


def test_flat_round_trip_identical_outputs():
    pol = make_policy(belief_dim=K)
    other = make_policy(belief_dim=K, seed=5)
    s, e = randn(10, S), randn(10, K, seed=2)
    assert not torch.equal(pol(s, e), other(s, e))
    other.set_flat(pol.get_flat())
    assert torch.equal(other.get_flat(), pol.get_flat())
    assert torch.equal(other(s, e), pol(s, e))
    with pytest.raises(ValueError, match=r"theta: expected shape \(\d+,\)"):
        pol.set_flat(torch.zeros(pol.num_params + 1))


def test_init_deterministic_and_scaled():
    a, b = make_policy(seed=3), make_policy(seed=3)
    assert torch.equal(a.get_flat(), b.get_flat())
    c = make_policy(seed=3, init_std=0.1)
    torch.testing.assert_close(c.get_flat(), 0.1 * a.get_flat(), rtol=1e-14, atol=0)
    state = torch.random.get_rng_state()
    make_policy(seed=4)
    assert torch.equal(state, torch.random.get_rng_state())  # no draw from the global RNG


@pytest.mark.parametrize("belief_dim", [0, K])
def test_population_forward_equals_loop(belief_dim: int):
    pol = make_policy(belief_dim=belief_dim, hidden=(8, 6))
    pol.set_input_normalization(torch.tensor([0.1, -0.2, 0.3]), torch.tensor([0.5, 2.0, 0.07]))
    C, P = 5, 7
    thetas = randn(C, pol.num_params, seed=3)
    s = randn(C, P, S, seed=4)
    e = randn(C, P, belief_dim, seed=5) if belief_dim else None
    out = pol.population_forward(thetas, s, e)
    assert out.shape == (C, P, A) and out.dtype == torch.float64
    loop = torch.empty(C, P, A, dtype=torch.float64)
    for c in range(C):
        pol.set_flat(thetas[c])
        loop[c] = pol(s[c], None if e is None else e[c])
    torch.testing.assert_close(out, loop, rtol=0, atol=1e-12)
    # a leading dim of 1 broadcasts over C (common start states)
    out1 = pol.population_forward(thetas, s[:1], None if e is None else e[:1])
    torch.testing.assert_close(
        out1[2],
        pol.population_forward(thetas[2:3], s[:1], None if e is None else e[:1])[0],
        rtol=0,
        atol=1e-12,
    )


def test_belief_input():
    pol = make_policy(belief_dim=K)
    s = randn(6, S)
    e1, e2 = randn(6, K, seed=7), randn(6, K, seed=8)
    assert (pol(s, e1) - pol(s, e2)).abs().max() > 1e-3
    with pytest.raises(ValueError, match="belief embedding"):
        pol(s)
    with pytest.raises(ValueError, match=r"e: expected last dim K=4"):
        pol(s, randn(6, K + 1))
    with pytest.raises(ValueError, match="belief embedding"):
        pol.population_forward(pol.get_flat()[None], s[None])
    # without belief input e is ignored
    plain = make_policy()
    torch.testing.assert_close(plain(s, e1), plain(s), rtol=0, atol=0)


def test_actions_within_bounds_for_huge_weights():
    pol = make_policy(init_std=1e6)
    s = randn(200, S) * 100
    a = pol(s)
    low, high = pol.action_low, pol.action_high
    assert ((a >= low) & (a <= high)).all()
    assert (a == low).any() or (a == high).any()  # saturated
    thetas = randn(4, pol.num_params) * 1e8
    out = pol.population_forward(thetas, s.expand(4, -1, -1))
    assert ((out >= low) & (out <= high)).all()
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("belief_dim", [0, K])
def test_renormalization_keeps_the_function(belief_dim: int):
    pol = make_policy(belief_dim=belief_dim, hidden=(8, 6))
    pol.set_input_normalization(torch.tensor([0.1, -0.2, 0.3]), torch.tensor([0.5, 2.0, 0.07]))
    s = randn(4, 6, S, seed=7) * 3
    e = randn(4, 6, belief_dim, seed=8) if belief_dim else None
    before = pol(s, e)
    thetas = randn(3, pol.num_params, seed=9)
    # the slow, obvious version of the re-expressed weights: each candidate through set_flat
    pop_before = pol.population_forward(thetas, s[:3], e[:3] if belief_dim else None)
    new_mean, new_std = torch.tensor([-1.0, 0.4, 2.0]), torch.tensor([0.2, 5.0, 1.5])
    pol.set_input_normalization(new_mean, new_std, keep_function=True)
    assert torch.equal(pol.state_mean, new_mean) and torch.equal(pol.state_std, new_std)
    torch.testing.assert_close(pol(s, e), before, rtol=0, atol=1e-12)
    # a plain reset changes the actions: the premise that keep_function matters
    plain = make_policy(belief_dim=belief_dim, hidden=(8, 6))
    plain.set_input_normalization(torch.tensor([0.1, -0.2, 0.3]), torch.tensor([0.5, 2.0, 0.07]))
    plain.set_input_normalization(new_mean, new_std)
    assert (plain(s, e) - before).abs().max() > 0.1
    # population weights re-expressed one candidate at a time give the same map as well
    moved = []
    for theta in thetas:
        p = make_policy(belief_dim=belief_dim, hidden=(8, 6))
        p.set_input_normalization(torch.tensor([0.1, -0.2, 0.3]), torch.tensor([0.5, 2.0, 0.07]))
        p.set_flat(theta)
        p.set_input_normalization(new_mean, new_std, keep_function=True)
        moved.append(p.get_flat())
    pop_after = pol.population_forward(torch.stack(moved), s[:3], e[:3] if belief_dim else None)
    torch.testing.assert_close(pop_after, pop_before, rtol=0, atol=1e-12)


def test_input_normalization_used():
    pol = make_policy()
    s = randn(5, S)
    mean, std = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([0.5, 3.0, 0.07])
    ref = pol((s - mean) / std)
    pol.set_input_normalization(mean, std)
    torch.testing.assert_close(pol(s), ref, rtol=0, atol=1e-14)
    pol.set_input_normalization(torch.zeros(S), torch.zeros(S))  # floored, no division by 0
    assert torch.isfinite(pol(s)).all() and (pol.state_std > 0).all()
    with pytest.raises(ValueError, match=r"mean: expected shape \(3,\)"):
        pol.set_input_normalization(torch.zeros(S + 1), torch.ones(S))
    sd = pol.state_dict()
    assert {"state_mean", "state_std", "action_low", "action_high"} <= set(sd)


def test_constructor_validation():
    with pytest.raises(ValueError, match="action_high"):
        MLPPolicy(S, A, action_low=1.0, action_high=1.0)
    with pytest.raises(ValueError, match=r"action_low: expected a scalar or shape \(2,\)"):
        MLPPolicy(S, A, action_low=[-1.0, -1.0, -1.0], action_high=1.0)
    with pytest.raises(ValueError, match="state_dim"):
        MLPPolicy(0, A, action_low=-1.0, action_high=1.0)
    pol = MLPPolicy(S, A, action_low=-1.0, action_high=1.0, hidden=())
    assert pol.num_params == S * A + A
    with pytest.raises(ValueError, match=r"s: expected last dim S=3"):
        pol(randn(4, S + 1))
    with pytest.raises(ValueError, match=r"thetas: expected shape \(C, 8\)"):
        pol.population_forward(randn(2, 9), randn(2, 3, S))


def test_check_policy_accepts_mlp():
    check_policy(make_policy(), S, A, 0)
    check_policy(make_policy(belief_dim=K, dtype=torch.float32), S, A, K)


class _WrongShapePolicy(torch.nn.Module):
    """A user policy whose population_forward drops the particle dim."""

    def __init__(self) -> None:
        super().__init__()
        self.inner = make_policy()
        self.state_dim, self.action_dim, self.belief_dim = S, A, 0

    @property
    def num_params(self) -> int:
        return self.inner.num_params

    def get_flat(self) -> Tensor:
        return self.inner.get_flat()

    def set_flat(self, theta: Tensor) -> None:
        self.inner.set_flat(theta)

    def forward(self, s: Tensor, e: Tensor | None = None) -> Tensor:
        return self.inner(s, e)

    def population_forward(self, thetas: Tensor, s: Tensor, e: Tensor | None = None) -> Tensor:
        return self.inner.population_forward(thetas, s, e).mean(dim=1)


def test_check_policy_rejects_wrong_policies():
    with pytest.raises(ValueError, match=r"expected shape \(2, 3, 2\) \(C, P, A\), got \(2, 2\)"):
        check_policy(_WrongShapePolicy(), S, A, 0)
    with pytest.raises(ValueError, match=r"policy.action_dim: expected 3, got 2"):
        check_policy(make_policy(), S, 3, 0)
    with pytest.raises(ValueError, match=r"policy.belief_dim: expected 4, got 0.*belief_dim=4"):
        check_policy(make_policy(), S, A, K)
    with pytest.raises(ValueError, match="lacks the PopulationPolicy members"):
        check_policy(torch.nn.Linear(S, A), S, A, 0)
