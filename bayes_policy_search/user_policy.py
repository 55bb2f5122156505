"""A user's policy as a population policy: any ``nn.Module`` whose ``forward(s, e=None)`` maps
states (and belief embeddings) to actions (:class:`ModulePolicy`: parameters flattened for
CMA-ES, the population evaluated by ``torch.func.functional_call`` under ``vmap``), or an
object that implements :class:`~bayes_policy_search.policy.PopulationPolicy` itself, checked
against the rollout's shapes (:func:`check_policy`).

Dimension names: C candidates, P particles, S state dim, A action dim, K belief embedding size.
"""

from __future__ import annotations

import inspect
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from bayes_policy_search.policy import PopulationPolicy, action_bound

_PROTOCOL_MEMBERS = (
    "state_dim",
    "action_dim",
    "belief_dim",
    "num_params",
    "get_flat",
    "set_flat",
    "forward",
    "population_forward",
)


def check_policy(policy: object, state_dim: int, action_dim: int, belief_dim: int) -> None:
    """Raise ``ValueError`` with a clear message if ``policy`` does not fit the rollout.

    Checks the :class:`PopulationPolicy` members, the declared dims, the flat vector length, a
    ``set_flat(get_flat())`` round trip, the output shapes of ``forward`` (P, A) and
    ``population_forward`` (C, P, A) on a tiny dummy input, and that both agree on the current
    parameters. ``set_flat`` is called with the policy's own parameters, so it is left unchanged.

    Args:
        policy: the user-supplied policy.
        state_dim: S the rollout feeds.
        action_dim: A the env expects.
        belief_dim: K of the belief embedding the rollout feeds (0 when belief input is off).
    """
    name = type(policy).__name__
    missing = [m for m in _PROTOCOL_MEMBERS if not hasattr(policy, m)]
    if missing:
        raise ValueError(
            f"policy: {name} lacks the PopulationPolicy members {missing} "
            f"(expected all of {list(_PROTOCOL_MEMBERS)})"
        )
    for attr, expected in (
        ("state_dim", state_dim),
        ("action_dim", action_dim),
        ("belief_dim", belief_dim),
    ):
        got = getattr(policy, attr)
        if got != expected:
            hint = ""
            if attr == "belief_dim":
                hint = (
                    " (the rollout's belief input is "
                    + ("on" if expected else "off")
                    + f": build the policy with belief_dim={expected})"
                )
            raise ValueError(f"policy.{attr}: expected {expected}, got {got}{hint}")

    n = policy.num_params  # type: ignore[attr-defined]
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"policy.num_params: expected a positive integer, got {n!r}")
    theta = policy.get_flat()  # type: ignore[attr-defined]
    if not isinstance(theta, Tensor) or theta.shape != (n,):
        shape = tuple(theta.shape) if isinstance(theta, Tensor) else type(theta).__name__
        raise ValueError(f"policy.get_flat(): expected a tensor of shape ({n},), got {shape}")
    policy.set_flat(theta.clone())  # type: ignore[attr-defined]
    again = policy.get_flat()  # type: ignore[attr-defined]
    if again.shape != (n,) or not torch.equal(again, theta):
        raise ValueError("policy.set_flat(get_flat()): expected the same vector back, it changed")

    n_cand, n_part = 2, 3
    gen = torch.Generator().manual_seed(0)
    s = torch.randn(n_cand, n_part, state_dim, generator=gen, dtype=theta.dtype).to(theta.device)
    e = None
    if belief_dim > 0:
        e = torch.rand(n_cand, n_part, belief_dim, generator=gen, dtype=theta.dtype)
        e = e.to(theta.device)
    with torch.no_grad():
        single = policy.forward(s[0], None if e is None else e[0])  # type: ignore[attr-defined]
        if tuple(single.shape) != (n_part, action_dim):
            raise ValueError(
                f"policy.forward(s (P, S), e): expected shape ({n_part}, {action_dim}) (P, A), "
                f"got {tuple(single.shape)}"
            )
        thetas = theta.unsqueeze(0).expand(n_cand, n).clone()
        out = policy.population_forward(thetas, s, e)  # type: ignore[attr-defined]
    if tuple(out.shape) != (n_cand, n_part, action_dim):
        raise ValueError(
            f"policy.population_forward(thetas (C, n), s (C, P, S), e): expected shape "
            f"({n_cand}, {n_part}, {action_dim}) (C, P, A), got {tuple(out.shape)}"
        )
    if not torch.isfinite(out).all():
        raise ValueError("policy.population_forward: expected finite actions, got NaN/inf")
    tol = 1e-5 * (1.0 + float(single.abs().max()))
    if float((out[0].to(single.dtype) - single).abs().max()) > tol:
        raise ValueError(
            "policy.population_forward(get_flat()) disagrees with policy.forward: the flat "
            "layout used by population_forward must match get_flat/set_flat"
        )


class ModulePolicy(nn.Module):
    """A user's ``nn.Module`` as a population policy: ``a = clip(module(s, e), low, high)``.

    The module is written the ordinary way: ``forward(s)`` (belief input off) or
    ``forward(s, e=None)`` with ``s (..., S)`` raw states and ``e (..., K)`` belief embeddings,
    returning ``(..., A)`` actions. The flat vector of CMA-ES is
    ``torch.nn.utils.parameters_to_vector(module.parameters())``; a population of C vectors
    runs as one ``vmap`` of ``torch.func.functional_call`` (buffers shared), and modules that
    ``vmap`` cannot trace fall back to a loop over C (a warning says so). Actions outside the
    box are clipped to it, the same in imagined and real episodes.

    Args:
        module: the user's module; its parameters are the search space, its own
            initialisation the start of the first search.
        state_dim, action_dim: S and A.
        belief_dim: K (0: ``forward`` is called with ``s`` only).
        action_low, action_high: the action box, scalar or (A,).
    """

    def __init__(
        self,
        module: nn.Module,
        state_dim: int,
        action_dim: int,
        belief_dim: int,
        action_low: float | Sequence[float] | np.ndarray | Tensor,
        action_high: float | Sequence[float] | np.ndarray | Tensor,
    ) -> None:
        super().__init__()
        if not isinstance(module, nn.Module):
            raise ValueError(f"policy must be an nn.Module, received {type(module).__name__}")
        params = dict(module.named_parameters())
        if not params:
            raise ValueError(f"policy {type(module).__name__} has no parameters to search over")
        dtypes = {p.dtype for p in params.values()}
        if len(dtypes) != 1 or not next(iter(dtypes)).is_floating_point:
            raise ValueError(f"policy parameters must share one float dtype, received {dtypes}")
        try:
            sig = inspect.signature(module.forward)
            takes_e = "e" in sig.parameters or len(sig.parameters) >= 2
        except (TypeError, ValueError):
            takes_e = True
        if belief_dim > 0 and not takes_e:
            raise ValueError(
                f"policy {type(module).__name__}.forward takes no belief embedding, but belief "
                f"input is on (K={belief_dim}): write forward(self, s, e=None) or set "
                f"belief_input=False"
            )
        self.module = module
        self.state_dim, self.action_dim, self.belief_dim = state_dim, action_dim, belief_dim
        self._names = list(params)
        self._shapes = [p.shape for p in params.values()]
        self._numels = [p.numel() for p in params.values()]
        self._num_params = sum(self._numels)
        dtype = next(iter(dtypes))
        self.register_buffer(
            "action_low", action_bound(action_low, "action_low", action_dim, dtype)
        )
        self.register_buffer(
            "action_high", action_bound(action_high, "action_high", action_dim, dtype)
        )
        self._vmap = True

    @property
    def num_params(self) -> int:
        return self._num_params

    def get_flat(self) -> Tensor:
        return torch.nn.utils.parameters_to_vector(self.module.parameters()).detach().clone()

    def set_flat(self, theta: Tensor | np.ndarray) -> None:
        theta = torch.as_tensor(theta)
        if theta.shape != (self.num_params,):
            raise ValueError(
                f"theta: expected shape ({self.num_params},) (num_params), got {tuple(theta.shape)}"
            )
        p0 = next(self.module.parameters())
        with torch.no_grad():
            torch.nn.utils.vector_to_parameters(
                theta.detach().to(dtype=p0.dtype, device=p0.device), self.module.parameters()
            )

    def _call(self, params: dict[str, Tensor], s: Tensor, e: Tensor | None) -> Tensor:
        args = (s,) if self.belief_dim == 0 else (s, e)
        return functional_call(self.module, params, args)

    def _clip(self, a: Tensor, lead: tuple[int, ...]) -> Tensor:
        if a.shape != (*lead, self.action_dim):
            raise ValueError(
                f"policy {type(self.module).__name__} returned actions of shape "
                f"{tuple(a.shape)}, expected {(*lead, self.action_dim)} (..., A)"
            )
        return torch.minimum(torch.maximum(a, self.action_low), self.action_high)

    def forward(self, s: Tensor, e: Tensor | None = None) -> Tensor:
        """Actions (..., A) of the current parameters for states (..., S)."""
        dtype = self.action_low.dtype
        e = None if self.belief_dim == 0 or e is None else e.to(dtype)
        a = self._call(dict(self.module.named_parameters()), s.to(dtype), e)
        return self._clip(a, tuple(s.shape[:-1]))

    def population_forward(self, thetas: Tensor, s: Tensor, e: Tensor | None = None) -> Tensor:
        """Actions (C, P, A) of C flat vectors (C, n) on states (C or 1, P, S)."""
        C, dtype = thetas.shape[0], self.action_low.dtype
        thetas = thetas.to(dtype=dtype, device=self.action_low.device)
        s = s.to(dtype).expand(C, *s.shape[1:])
        if e is not None and self.belief_dim > 0:
            e = e.to(dtype).expand(C, *e.shape[1:])
        else:
            e = None
        chunks = torch.split(thetas, self._numels, dim=1)
        params = {n: c.reshape(C, *shape) for n, c, shape in zip(self._names, chunks, self._shapes)}
        if self._vmap:
            try:
                in_dims = (0, 0, None if e is None else 0)
                a = vmap(self._call, in_dims=in_dims)(params, s, e)
            except Exception as exc:  # a module vmap cannot trace: loop (slower, same result)
                warnings.warn(
                    f"policy {type(self.module).__name__}: torch.func.vmap failed ({exc}); "
                    f"evaluating the population in a loop over candidates",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self._vmap = False
        if not self._vmap:
            rows = [
                self._call({n: p[c] for n, p in params.items()}, s[c], None if e is None else e[c])
                for c in range(C)
            ]
            a = torch.stack(rows)
        return self._clip(a, (C, s.shape[1]))


def as_population_policy(
    policy: object,
    state_dim: int,
    action_dim: int,
    belief_dim: int,
    action_low: Tensor,
    action_high: Tensor,
) -> PopulationPolicy:
    """``policy`` itself if it has the :class:`PopulationPolicy` members, else a plain
    ``nn.Module`` wrapped in :class:`ModulePolicy`; checked by :func:`check_policy`."""
    if not all(hasattr(policy, m) for m in _PROTOCOL_MEMBERS):
        if not isinstance(policy, nn.Module):
            raise ValueError(
                f"policy must be an nn.Module with forward(s, e=None) or a PopulationPolicy, "
                f"received {type(policy).__name__}"
            )
        policy = ModulePolicy(policy, state_dim, action_dim, belief_dim, action_low, action_high)
    check_policy(policy, state_dim, action_dim, belief_dim)
    return policy  # type: ignore[return-value]
