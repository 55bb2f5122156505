"""Start states that continue the search's own imagined episodes past the horizon.

``BPSConfig.continued_starts`` (not in the thesis). An H-step fitness from reset states cannot
see a policy fail after step H, even where the models predict that failure: on
InvertedPendulum a policy whose cart drifts into the rail's end after about 450 steps scores
the 150-step maximum (docs/findings.md). A longer horizon sees it, at a cost that grows with
H. Instead, a few of the P particles of each generation start where the generation before left
the best candidate's imagined particles after its H steps, and so on, generation after
generation: their fitness is the return over steps H..2H, 2H..3H, ... of an imagined episode
of the search's recent policies, at no extra rollout steps: the engine returns every
candidate's end states (``RolloutResult.end_states``). The real visited starts of
``visited_starts`` do the same from real episodes, which reach states a new policy will only
visit once it has run.

A continued particle is dropped where it ended (the task's termination or boundary), left the
finite states, or would run past the real episode's length; its slot is refilled from the best
candidate's other particles at their step H.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["ContinuedStarts"]


class ContinuedStarts:
    """The continued particles of one CMA-ES search (``num`` slots).

    Args:
        num: how many of the P particles continue imagined episodes (at most P - 1).
        horizon: H, the imagined steps of one generation's rollout.
        episode_steps: the real episode's length in decisions (a continued particle stops
            before it would run past it); None: no limit.
        generator: picks which of the best candidate's particles refill a free slot.
    """

    def __init__(
        self, num: int, horizon: int, episode_steps: int | None, generator: torch.Generator
    ) -> None:
        self.num, self.horizon, self.episode_steps = int(num), int(horizon), episode_steps
        self.generator = generator
        self.states: Tensor | None = None  # (k, S) starts of the continued particles
        self.steps = torch.zeros(0, dtype=torch.long)  # (k,) imagined steps already behind them

    def starts(self, sample: Callable[[int, torch.Generator], Tensor], P: int) -> Tensor:
        """``(P, S)`` start states: ``P - k`` fresh draws of ``sample`` first, then the ``k``
        continued states (none before the first :meth:`advance`)."""
        k = 0 if self.states is None else len(self.states)
        fresh = sample(P - k, self.generator)
        return fresh if k == 0 else torch.cat([fresh, self.states.to(fresh.dtype)], 0)

    def advance(self, end_states: Tensor, alive: Tensor) -> None:
        """Continue from the best candidate's rollout on the last :meth:`starts`: its
        particles' states after H steps ``(P, S)`` and whether each is still running
        ``(P,)``. Continued particles that may go on keep their slots (in order); free slots
        take fresh particles' end states, drawn without replacement."""
        P = end_states.shape[0]
        k = 0 if self.states is None else len(self.states)
        steps = torch.cat([torch.full((P - k,), self.horizon), self.steps + self.horizon])
        ok = alive.reshape(-1).bool() & torch.isfinite(end_states).all(-1)
        if self.episode_steps is not None:
            ok &= steps + self.horizon <= self.episode_steps
        kept = [i for i in range(P - k, P) if ok[i]][: self.num]
        fresh = [i for i in range(P - k) if ok[i]]
        order = torch.randperm(len(fresh), generator=self.generator).tolist()
        chosen = kept + [fresh[j] for j in order][: self.num - len(kept)]
        if not chosen:
            self.states, self.steps = None, torch.zeros(0, dtype=torch.long)
            return
        index = torch.as_tensor(chosen)
        self.states = end_states[index].detach().to(torch.float64).clone()
        self.steps = steps[index]

    def weights(self, P: int, gamma: float) -> Tensor:
        """``(P,)`` fitness weights of the particles of the last :meth:`starts`, for
        ``continued_weights = "discount"``: 1 for a fresh particle, ``gamma**t`` for a
        continued one ``t`` imagined steps into its episode (its H steps are steps t..t+H of
        the episode's discounted return)."""
        w = torch.ones(P, dtype=torch.float64)
        k = len(self.steps) if self.states is not None else 0
        if k:
            w[P - k :] = gamma ** self.steps.double()
        return w

    @property
    def mean_steps(self) -> float:
        """Mean imagined steps behind the continued particles' starts (0 with none)."""
        return float(self.steps.double().mean()) if len(self.steps) else 0.0
