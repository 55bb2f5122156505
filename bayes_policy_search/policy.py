"""Deterministic policies over a flat weight vector, with a batched population forward.

The thesis policy (3.2, 4.1.3) is a small tanh MLP whose output is squashed into the action box:

    a = center + half_range * tanh(MLP([(s - s_mean) / s_std, e]))

with ``center = (high + low) / 2`` and ``half_range = (high - low) / 2``; ``e`` is the K-dim
belief embedding of a particle (absent when belief input is off). CMA-ES searches over one flat
vector holding all weights and biases; :meth:`MLPPolicy.population_forward` evaluates C such
vectors on C x P inputs at once, one batched matmul per layer.

Any other ``nn.Module`` whose ``forward(s, e=None)`` maps states (and embeddings) to actions
becomes a population policy through :mod:`bayes_policy_search.user_policy`.

Dimension names: C candidates, P particles, S state dim, A action dim, K belief embedding size.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["MLPPolicy", "PopulationPolicy", "action_bound"]

# Floor on the per-dimension input scale: a state dimension that never varied in the data would
# otherwise divide by zero.
_STD_EPS = 1e-8


@runtime_checkable
class PopulationPolicy(Protocol):
    """What the rollout engine and CMA-ES need from a policy; plug in any module that has it.

    The flat vector returned by ``get_flat`` is the search space of CMA-ES. ``population_forward``
    must agree with ``set_flat(thetas[c])`` followed by ``forward`` for every candidate c.
    """

    state_dim: int
    action_dim: int
    belief_dim: int

    @property
    def num_params(self) -> int:
        """Length n of the flat parameter vector."""
        ...

    def get_flat(self) -> Tensor:
        """Current parameters as a detached (n,) tensor."""
        ...

    def set_flat(self, theta: Tensor) -> None:
        """Load an (n,) parameter vector (inverse of ``get_flat``)."""
        ...

    def forward(self, s: Tensor, e: Tensor | None = None) -> Tensor:
        """Actions (..., A) for states (..., S) and belief embeddings (..., K) or None."""
        ...

    def population_forward(self, thetas: Tensor, s: Tensor, e: Tensor | None = None) -> Tensor:
        """Actions (C, P, A) of C parameter vectors (C, n) on states (C, P, S)."""
        ...


def action_bound(
    value: float | Sequence[float] | np.ndarray | Tensor,
    name: str,
    action_dim: int,
    dtype: torch.dtype,
) -> Tensor:
    t = torch.as_tensor(value, dtype=dtype).detach().clone()
    if t.ndim == 0:
        t = t.expand(action_dim).clone()
    if t.shape != (action_dim,):
        raise ValueError(
            f"{name}: expected a scalar or shape ({action_dim},) (A = action_dim), "
            f"got shape {tuple(t.shape)}"
        )
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: expected finite bounds, got {t.tolist()}")
    return t


class MLPPolicy(nn.Module):
    """``a = center + half_range * tanh(MLP([(s - s_mean)/s_std, e]))``, tanh hidden layers.

    Thesis 3.2 / 4.1.3: one hidden layer of 8 tanh units (``hidden=(8,)``). Weights and biases
    are drawn i.i.d. from ``N(0, init_std^2)`` with ``generator`` (the seed code started CMA-ES
    from N(0, 1) weights); ``generator=None`` draws from torch's default generator, as
    ``nn.Linear`` would.

    Flat layout (``get_flat`` / ``set_flat`` / ``population_forward``): for each layer in order,
    input to output, its weight matrix (out, in) in row-major order, then its bias (out,). Layer
    sizes are ``[S + K, *hidden, A]``.

    Args:
        state_dim: S.
        action_dim: A.
        action_low: lower action bound, scalar or (A,).
        action_high: upper action bound, scalar or (A,); strictly above ``action_low``.
        belief_dim: K, size of the belief embedding input; 0 means the policy sees ``s`` only.
        hidden: hidden layer widths; ``()`` gives a linear policy inside the tanh squash.
        generator: source of the initial weights.
        dtype: parameter and buffer dtype.
        init_std: standard deviation of the initial weights and biases.
    """

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        action_low: float | Sequence[float] | np.ndarray | Tensor,
        action_high: float | Sequence[float] | np.ndarray | Tensor,
        belief_dim: int = 0,
        hidden: tuple[int, ...] = (8,),
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        init_std: float = 1.0,
    ) -> None:
        super().__init__()
        for name, value, low in (
            ("state_dim", state_dim, 1),
            ("action_dim", action_dim, 1),
            ("belief_dim", belief_dim, 0),
        ):
            if not isinstance(value, int | np.integer) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        hidden = tuple(hidden)
        if any(not isinstance(h, int | np.integer) or h < 1 for h in hidden):
            raise ValueError(f"hidden: expected a tuple of positive integers, got {hidden!r}")
        if not (np.isfinite(init_std) and init_std >= 0):
            raise ValueError(f"init_std: expected a finite value >= 0, got {init_std!r}")
        self.state_dim = int(state_dim)
        self.action_dim = int(action_dim)
        self.belief_dim = int(belief_dim)
        self.hidden = tuple(int(h) for h in hidden)

        low_t = action_bound(action_low, "action_low", self.action_dim, dtype)
        high_t = action_bound(action_high, "action_high", self.action_dim, dtype)
        if not (high_t > low_t).all():
            raise ValueError(
                f"action_high: expected > action_low elementwise, got low={low_t.tolist()}, "
                f"high={high_t.tolist()}"
            )
        self.register_buffer("action_low", low_t)
        self.register_buffer("action_high", high_t)
        self.register_buffer("state_mean", torch.zeros(self.state_dim, dtype=dtype))
        self.register_buffer("state_std", torch.ones(self.state_dim, dtype=dtype))

        sizes = [self.state_dim + self.belief_dim, *self.hidden, self.action_dim]
        self._layer_sizes: list[tuple[int, int]] = list(itertools.pairwise(sizes))  # (in, out)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in self._layer_sizes:
            # torch.empty + normal_(generator): nn.Linear's own init would draw from the global RNG.
            w = torch.empty(n_out, n_in, dtype=dtype).normal_(0.0, 1.0, generator=generator)
            b = torch.empty(n_out, dtype=dtype).normal_(0.0, 1.0, generator=generator)
            self.weights.append(nn.Parameter(w * init_std))
            self.biases.append(nn.Parameter(b * init_std))
        self._num_params = sum(n_out * n_in + n_out for n_in, n_out in self._layer_sizes)

    # ---------------------------------------------------------------- properties and layout
    @property
    def num_params(self) -> int:
        """n = sum over layers of out * in + out."""
        return self._num_params

    @property
    def dtype(self) -> torch.dtype:
        return self.state_mean.dtype

    def _slices(self) -> list[tuple[int, int, int, int, int]]:
        """Per layer ``(w_start, b_start, b_end, n_in, n_out)`` in the flat layout."""
        out, off = [], 0
        for n_in, n_out in self._layer_sizes:
            w_start, b_start = off, off + n_out * n_in
            off = b_start + n_out
            out.append((w_start, b_start, off, n_in, n_out))
        return out

    def normalise_to_data(self, obs: Tensor, keep_function: bool) -> None:
        """Normalise the state input with the statistics of the observed states ``obs (N, S)``
        (:meth:`set_input_normalization`). The agent keeps the input-output map after the first
        policy episode, so each refit does not silently change the policy that CMA-ES
        warm-starts from and the incumbent check defends."""
        self.set_input_normalization(obs.mean(0), obs.std(0), keep_function=keep_function)

    def set_input_normalization(
        self, mean: Tensor | np.ndarray, std: Tensor | np.ndarray, keep_function: bool = False
    ) -> None:
        """Set the state normalisation ``(s - mean) / std``; ``std`` is floored at 1e-8.

        With ``keep_function`` the first layer's state columns and bias are re-expressed for the
        new normalisation, so the policy computes the same actions as before (up to rounding):
        with ``x = (s - m) / d`` and ``x' = (s - m') / d'``, ``W x + b = W' x' + b'`` for
        ``W' = W diag(d' / d)`` and ``b' = b + W (m' - m) / d``. The agent uses it when it
        refits on more data, so that CMA-ES warm-starts from, and the incumbent check compares,
        the policy that actually ran (a plain reset would silently change it).

        Args:
            mean: (S,) state mean, e.g. of the data set.
            std: (S,) state standard deviation.
            keep_function: keep the input-output map; False only replaces the statistics.
        """
        tensors = []
        for name, value in (("mean", mean), ("std", std)):
            t = torch.as_tensor(value).detach()
            if t.shape != (self.state_dim,):
                raise ValueError(
                    f"{name}: expected shape ({self.state_dim},) (S = state_dim), "
                    f"got {tuple(t.shape)}"
                )
            if not torch.isfinite(t).all():
                raise ValueError(f"{name}: expected finite values, got {t.tolist()}")
            tensors.append(t.to(dtype=self.state_mean.dtype, device=self.state_mean.device))
        new_mean, new_std = tensors[0], tensors[1].clamp_min(_STD_EPS)
        if keep_function:
            S = self.state_dim
            with torch.no_grad():
                w, b = self.weights[0], self.biases[0]
                b.add_(w[:, :S] @ ((new_mean - self.state_mean) / self.state_std))
                w[:, :S].mul_(new_std / self.state_std)
        self.state_mean.copy_(new_mean)
        self.state_std.copy_(new_std)

    def get_flat(self) -> Tensor:
        """All weights and biases as a detached (n,) tensor, in the layout of the class doc."""
        parts = []
        for w, b in zip(self.weights, self.biases):
            parts.append(w.detach().reshape(-1))
            parts.append(b.detach())
        return torch.cat(parts).clone()

    def set_flat(self, theta: Tensor | np.ndarray) -> None:
        """Load an (n,) vector in the layout of ``get_flat``."""
        theta = torch.as_tensor(theta)
        if theta.shape != (self.num_params,):
            raise ValueError(
                f"theta: expected shape ({self.num_params},) (num_params), got {tuple(theta.shape)}"
            )
        theta = theta.detach().to(dtype=self.dtype, device=self.state_mean.device)
        with torch.no_grad():
            for (w_start, b_start, b_end, n_in, n_out), w, b in zip(
                self._slices(), self.weights, self.biases
            ):
                w.copy_(theta[w_start:b_start].reshape(n_out, n_in))
                b.copy_(theta[b_start:b_end])

    # ---------------------------------------------------------------- forward passes
    def _inputs(self, s: Tensor, e: Tensor | None, arg: str) -> Tensor:
        """Normalised ``[s, e]`` with broadcast leading dims; checks the last dims."""
        if s.ndim < 1 or s.shape[-1] != self.state_dim:
            raise ValueError(
                f"{arg}: expected last dim S={self.state_dim}, got shape {tuple(s.shape)}"
            )
        x = (s.to(self.dtype) - self.state_mean) / self.state_std
        if self.belief_dim == 0:
            return x  # belief input off: e is ignored
        if e is None:
            raise ValueError(
                f"e: the policy has belief_dim K={self.belief_dim}, so a belief embedding of "
                f"shape (..., {self.belief_dim}) is required, got None"
            )
        if e.ndim < 1 or e.shape[-1] != self.belief_dim:
            raise ValueError(
                f"e: expected last dim K={self.belief_dim}, got shape {tuple(e.shape)}"
            )
        e = e.to(self.dtype)
        lead = torch.broadcast_shapes(x.shape[:-1], e.shape[:-1])
        return torch.cat([x.expand(*lead, -1), e.expand(*lead, -1)], dim=-1)

    def _squash(self, z: Tensor) -> Tensor:
        center = 0.5 * (self.action_high + self.action_low)
        half_range = 0.5 * (self.action_high - self.action_low)
        a = center + half_range * torch.tanh(z)
        # Rounding in center +- half_range may step one ulp outside the box.
        return torch.minimum(torch.maximum(a, self.action_low), self.action_high)

    def forward(self, s: Tensor, e: Tensor | None = None) -> Tensor:
        """Actions of the current parameters.

        Args:
            s: (..., S) states.
            e: (..., K) belief embeddings; required iff ``belief_dim > 0``, ignored otherwise.

        Returns:
            (..., A) actions in ``[action_low, action_high]``.
        """
        h = self._inputs(s, e, "s")
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.nn.functional.linear(h, w, b)
            if i < last:
                h = torch.tanh(h)
        return self._squash(h)

    def population_forward(self, thetas: Tensor, s: Tensor, e: Tensor | None = None) -> Tensor:
        """Actions of C parameter vectors at once: one ``baddbmm`` per layer, no loop over C.

        Args:
            thetas: (C, n) flat parameter vectors (layout of ``get_flat``).
            s: (C, P, S) states; a leading dim of 1 is broadcast over C.
            e: (C, P, K) or (1, P, K) belief embeddings; required iff ``belief_dim > 0``.

        Returns:
            (C, P, A) actions in ``[action_low, action_high]``.
        """
        if thetas.ndim != 2 or thetas.shape[1] != self.num_params:
            raise ValueError(
                f"thetas: expected shape (C, {self.num_params}) (n = num_params), "
                f"got {tuple(thetas.shape)}"
            )
        n_cand = thetas.shape[0]
        if s.ndim != 3 or s.shape[0] not in (1, n_cand):
            raise ValueError(
                f"s: expected shape ({n_cand}, P, {self.state_dim}) (C, P, S), got {tuple(s.shape)}"
            )
        bad_e = e is not None and (e.ndim != 3 or e.shape[0] not in (1, n_cand))
        if self.belief_dim > 0 and bad_e:
            raise ValueError(
                f"e: expected shape ({n_cand}, P, {self.belief_dim}) (C, P, K), "
                f"got {tuple(e.shape)}"  # type: ignore[union-attr]
            )
        h = self._inputs(s, e, "s")
        h = h.expand(n_cand, *h.shape[1:])
        thetas = thetas.to(dtype=self.dtype, device=self.state_mean.device)
        slices = self._slices()
        for i, (w_start, b_start, b_end, n_in, n_out) in enumerate(slices):
            # Views into the flat rows: W (C, out, in), b (C, 1, out).
            w = thetas[:, w_start:b_start].reshape(n_cand, n_out, n_in)
            b = thetas[:, b_start:b_end].unsqueeze(1)
            h = torch.baddbmm(b, h, w.transpose(1, 2))
            if i < len(slices) - 1:
                h = torch.tanh(h)
        return self._squash(h)

    def extra_repr(self) -> str:
        return (
            f"state_dim={self.state_dim}, action_dim={self.action_dim}, "
            f"belief_dim={self.belief_dim}, hidden={self.hidden}, num_params={self.num_params}"
        )
