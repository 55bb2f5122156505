"""Independent random streams of one agent seed (numpy ``SeedSequence``).

Every component draws from its own stream, spawned from the agent's seed, never from another
component's: the random features of each model, the policy's initial weights, the belief
embedding's projections, CMA-ES, the imagined rollouts' start states and noise, the random
actions of the first episodes and the reset seeds of the real episodes. ``SeedSequence``
hashes (seed, stream index), so the streams of one seed, and of seeds s and s + 1, share no
structure (unlike ``seed + 1``-style offsets, which overlap between neighbouring seeds).
"""

from __future__ import annotations

import numpy as np
import torch

from bayes_policy_search.validation import as_int

STREAMS = (
    "dynamics_features",
    "reward_features",
    "policy_init",
    "embedding",
    "cmaes",
    "rollouts",
    "random_actions",
    "episodes",
    "feature_draws",
)
"""The named streams, in spawn order (a new stream goes at the end, so old ones keep their
draws)."""


class Seeds:
    """The streams of one agent seed: ``Seeds(0).torch("rollouts")`` and friends."""

    def __init__(self, seed: int) -> None:
        self.seed = as_int("seed", seed, low=0)
        children = np.random.SeedSequence(self.seed).spawn(len(STREAMS))
        self._children = dict(zip(STREAMS, children))

    def _child(self, name: str) -> np.random.SeedSequence:
        if name not in self._children:
            raise KeyError(f"unknown random stream {name!r}; known: {list(STREAMS)}")
        return self._children[name]

    def int(self, name: str) -> int:
        """A 63-bit integer seed of stream ``name`` (for APIs that take an int)."""
        return int(self._child(name).generate_state(1, np.uint64)[0] >> np.uint64(1))

    def torch(self, name: str) -> torch.Generator:
        """A CPU ``torch.Generator`` seeded from stream ``name``."""
        return torch.Generator().manual_seed(self.int(name))

    def numpy(self, name: str) -> np.random.RandomState:
        """A legacy ``RandomState`` (MT19937) seeded from stream ``name`` (what ``cma`` takes)."""
        return np.random.RandomState(np.random.MT19937(self._child(name)))

    def episode_seed(self, episode: int) -> int:
        """The env reset seed of real episode ``episode`` (0-based), a 32-bit integer."""
        child = self._child("episodes")
        seq = np.random.SeedSequence(child.entropy, spawn_key=(*child.spawn_key, int(episode)))
        return int(seq.generate_state(1, np.uint32)[0])
