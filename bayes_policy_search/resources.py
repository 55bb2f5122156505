"""Resource checks before work starts: the memory a config's imagined rollouts need."""

from __future__ import annotations

import os

from bayes_policy_search.config import BPSConfig

_HEADROOM = 0.8  # refuse above this fraction of the memory available now


def rollout_bytes(config: BPSConfig, state_dim: int, action_dim: int = 1) -> int:
    """Bytes of the belief histories of the largest batch of imagined rollouts a config runs:
    per model ``G x B x H`` rows of ``D`` features (``config.rollout_dtype``) plus float64
    bookkeeping, with ``B`` candidates x particles (the search's or the checks'). ``D``
    counts the linear features of ``linear_features`` / ``reward_linear_features`` (one per
    model input)."""
    c = config
    item = 8 if c.rollout_dtype == "float64" else 4
    dyn_in = state_dim + action_dim
    dyn_d = c.features + (dyn_in if c.linear_features else 0)
    models = [(1 if c.shared_covariance else state_dim, dyn_d, state_dim)]
    if c.reward != "known":
        rew_in = dyn_in + (state_dim if c.reward_inputs != "sa" else 0)  # "task": at most sas
        models.append((1, c.reward_features + (rew_in if c.reward_linear_features else 0), 1))
    fitness_steps = c.horizon_max or c.horizon  # the largest the fitness horizon grows to
    horizon_check = c.incumbent_horizon or fitness_steps
    if horizon_check == "episode":
        raise ValueError(
            "rollout_bytes needs incumbent_horizon as a number of steps: resolve 'episode' "
            "with tasks.resolve_episode_horizon(config, time_limit) (the agent does)"
        )
    batches = [
        (c.cmaes.popsize * c.particles, fitness_steps),
        ((c.restarts + 2) * c.eval_particles, horizon_check),
    ]
    total = 0
    for batch, horizon in batches:
        H = horizon if c.belief_tracking else 1
        size = 0
        for G, D, out in models:
            per_group_out = out // G if G > 1 else out
            size += G * batch * H * (D * item + 8 * (per_group_out + 1)) + G * batch * D * 8 * 4
        total = max(total, size)
    return total


def available_bytes() -> int | None:
    """Memory available now (MemAvailable on Linux), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(config: BPSConfig, state_dim: int, action_dim: int = 1) -> None:
    """A one-line ValueError if the rollouts of ``config`` cannot fit in memory here."""
    need, have = rollout_bytes(config, state_dim, action_dim), available_bytes()
    if have is not None and need > _HEADROOM * have:
        raise ValueError(
            f"the imagined rollouts need about {need / 2**30:.1f} GiB (cmaes.popsize x "
            f"particles x horizon x features = {config.cmaes.popsize} x {config.particles} x "
            f"{config.horizon_max or config.horizon} x {config.features}), more than the "
            f"{have / 2**30:.1f} GiB available: reduce one of them"
        )
