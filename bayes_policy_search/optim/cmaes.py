"""CMA-ES over a flat parameter vector, around the ``cma`` package's ask/tell interface.

Policy search maximises the mean imagined return; ``cma`` minimises, so the negated fitness is
passed to ``tell``. The trainer owns its randomness (a ``np.random.RandomState``), runs exactly
``generations`` generations per :meth:`CMAESTrainer.optimize` call (its own budget loop, with
cma's termination criteria switched off) and never hands a non-finite value to ``tell``.

Dimension names: C candidates (the CMA-ES population), n the flat parameter length.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import cma
import numpy as np
import torch

from bayes_policy_search.validation import check_fields

__all__ = ["CMAESConfig", "CMAESResult", "CMAESTrainer"]


@dataclass(frozen=True)
class CMAESConfig:
    """Settings of one CMA-ES policy search (one call of ``optimize`` per epoch)."""

    sigma0: float = 2.0
    """Initial step size, restarted at every ``optimize`` call (seed code value)."""
    popsize: int = 16
    """Candidates per generation, C; at least 3 (cma refuses 2 without mirrored sampling, and
    its mirroring draws from numpy's global RNG)."""
    generations: int = 60
    """Generations per ``optimize`` call; always run in full."""
    report: Literal["mean", "best"] = "mean"
    """Which vector ``optimize`` returns as ``theta``: "mean" is the final distribution mean
    (``es.result.xfavorite``), "best" the best candidate evaluated in that call."""
    snapshots: int = 1
    """Vectors each call returns for a judge to weigh (``CMAESResult.snapshots``): the
    distribution mean after generations ``round(j G / k)``, ``j = 1 .. k - 1``, then ``theta``.
    1: ``theta`` alone."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.sigma0 <= 0:
            raise ValueError(f"sigma0: expected a finite value > 0, got {self.sigma0!r}")
        if self.popsize < 3:
            raise ValueError(f"popsize: expected an integer >= 3, got {self.popsize!r}")
        if self.generations < 1:
            raise ValueError(f"generations: expected an integer >= 1, got {self.generations!r}")
        if not 1 <= self.snapshots <= self.generations:
            raise ValueError(
                f"snapshots: expected an integer from 1 to generations ({self.generations}), "
                f"got {self.snapshots!r}"
            )


@dataclass
class CMAESResult:
    """Outcome of one ``optimize`` call."""

    theta: np.ndarray
    """(n,) the vector chosen by ``config.report``."""
    best_theta: np.ndarray
    """(n,) the candidate with the highest finite fitness evaluated in this call."""
    best_fitness: float
    """Its fitness (to maximise). With sampled rollouts it is optimistically biased."""
    snapshots: list[np.ndarray] = field(default_factory=list)
    """``config.snapshots`` (n,) vectors, the earliest first; the last is ``theta``."""
    history: list[dict[str, Any]] = field(default_factory=list)
    """Per generation: ``generation`` (0-based within the call), ``best`` and ``mean`` of the
    finite fitness values, ``sigma`` after the update, ``n_nonfinite`` candidates."""


# cma's termination criteria, all switched off: the budget loop in ``optimize`` decides, and a
# flat fitness (e.g. a reward that never varies) would otherwise stop cma after ~one generation.
# The loop never consults ``es.stop()``; these keep it empty for anyone who does.
_NO_TERMINATION: dict[str, Any] = {
    "maxiter": np.inf,
    "maxfevals": np.inf,
    "timeout": np.inf,
    "ftarget": -np.inf,
    "tolfun": 0,
    "tolfunhist": 0,
    "tolfunrel": 0,
    "tolflatfitness": np.inf,
    "tolx": 0,
    "tolstagnation": 0,
    "tolxstagnation": False,
    "tolfacupx": np.inf,
    "tolupsigma": np.inf,
    "tolconditioncov": 0,  # ill-conditioning is still alleviated by 'conditioncov_alleviate'
}

_QUIET: dict[str, Any] = {
    "verbose": -9,
    "verb_disp": 0,
    "verb_log": 0,  # nothing written to outcmaes/
    "verb_plot": 0,
    "verb_time": False,
    # cma reads versatile options from ./cma_signals.in when the file exists; never look.
    "signals_filename": "",
}


class CMAESTrainer:
    """CMA-ES with its own RNG; a fresh ``cma.CMAEvolutionStrategy`` per ``optimize`` call.

    Each call warm-starts at ``x0`` with step size ``sigma0``; the RandomState carries over
    between calls, so successive calls draw different samples and a whole run is reproducible
    from ``seed`` (and resumable through ``state_dict`` / ``load_state_dict``).

    Args:
        config: the search settings.
        seed: seed of the trainer's ``np.random.RandomState``.
        device: where the (C, n) float64 candidate tensor handed to ``fitness_fn`` lives.
    """

    def __init__(self, config: CMAESConfig, seed: int, device: str | torch.device = "cpu"):
        if not isinstance(config, CMAESConfig):
            raise ValueError(f"config: expected a CMAESConfig, got {type(config).__name__}")
        self.config = config
        self.seed = int(seed)
        self.device = torch.device(device)
        self._rng = np.random.RandomState(self.seed)

    def _options(self) -> dict[str, Any]:
        return {
            **_QUIET,
            **_NO_TERMINATION,
            "popsize": self.config.popsize,
            # seed=nan: cma would otherwise call np.random.seed(...) on numpy's global RNG.
            "seed": np.nan,
            "randn": self._rng.randn,
            # cma mirrors samples by default when popsize < 6, and its mirror count
            # (Mh.sround) draws from numpy's global RNG; no mirroring keeps all randomness in
            # self._rng. For popsize >= 6 this is cma's default anyway.
            "CMA_mirrors": 0,
        }

    def optimize(
        self,
        fitness_fn: Callable[[torch.Tensor], torch.Tensor],
        x0: np.ndarray | torch.Tensor,
        callback: Callable[[dict[str, Any]], None] | None = None,
    ) -> CMAESResult:
        """Run exactly ``config.generations`` generations from ``x0`` and maximise the fitness.

        Args:
            fitness_fn: maps candidates (C, n) float64 to (C,) fitness to MAXIMISE (e.g. mean
                imagined return). Non-finite entries are ranked last; all non-finite raises.
            x0: (n,) start of the search, e.g. the previous epoch's policy.
            callback: called with each generation's history entry, after the update, plus
                ``fitness``, the (C,) values as evaluated.

        Returns:
            A :class:`CMAESResult`.

        Raises:
            ValueError: ``x0`` is not a finite 1-D vector of length >= 2, or ``fitness_fn``
                returned a shape other than (C,).
            FloatingPointError: every candidate of a generation got a NaN/inf fitness.
        """
        if isinstance(x0, torch.Tensor):
            x0 = x0.detach().cpu().numpy()
        x0 = np.array(x0, dtype=np.float64)  # a copy: cma must not alias the caller's vector
        if x0.ndim != 1 or x0.shape[0] < 2:
            raise ValueError(
                f"x0: expected a 1-D parameter vector of length n >= 2, got shape {x0.shape}"
            )
        if not np.isfinite(x0).all():
            raise ValueError("x0: expected finite values, got NaN/inf")
        cfg = self.config
        es = cma.CMAEvolutionStrategy(x0, cfg.sigma0, self._options())

        history: list[dict[str, Any]] = []
        k = cfg.snapshots
        snap_after = {round(j * cfg.generations / k) - 1 for j in range(1, k)}
        snapshots: list[np.ndarray] = []
        best_theta = x0.copy()
        best_fitness = -math.inf
        for gen in range(cfg.generations):
            candidates = es.ask()
            thetas = torch.from_numpy(np.stack(candidates)).to(self.device)
            n_cand = thetas.shape[0]
            fitness = self._evaluate(fitness_fn, thetas, gen)
            raw = fitness.copy()

            finite = np.isfinite(fitness)
            n_nonfinite = int(n_cand - finite.sum())
            if n_nonfinite == n_cand:
                raise FloatingPointError(
                    f"CMA-ES generation {gen}: the rollout produced NaN/inf fitness for every "
                    f"one of the {n_cand} candidates"
                )
            worst = float(fitness[finite].min())
            if n_nonfinite:
                # cma would silently replace NaN by the median; rank non-finite candidates last.
                penalty = worst - 1e3 * (1.0 + abs(worst))
                if not math.isfinite(penalty):  # |worst| near the float64 limit
                    penalty = float(np.nextafter(worst, -np.inf))
                fitness = np.where(finite, fitness, penalty)
            es.tell(candidates, (-fitness).tolist())  # cma minimises

            i_best = int(np.argmax(np.where(finite, fitness, -np.inf)))
            gen_best = float(fitness[i_best])
            if gen_best > best_fitness:
                best_fitness = gen_best
                best_theta = np.array(candidates[i_best], dtype=np.float64)
            entry = {
                "generation": gen,
                "best": gen_best,
                "mean": float(fitness[finite].mean()),
                "sigma": float(es.sigma),
                "n_nonfinite": n_nonfinite,
            }
            history.append(entry)
            if gen in snap_after:
                snapshots.append(np.array(es.result.xfavorite, dtype=np.float64))
            if callback is not None:
                callback({**entry, "fitness": raw})  # (C,) as evaluated, NaN included

        if cfg.report == "mean":
            theta = np.array(es.result.xfavorite, dtype=np.float64)
        else:
            theta = best_theta.copy()
        return CMAESResult(
            theta=theta,
            best_theta=best_theta,
            best_fitness=best_fitness,
            snapshots=[*snapshots, theta.copy()],
            history=history,
        )

    def random_start(self, n: int, std: float = 1.0) -> np.ndarray:
        """(n,) i.i.d. ``N(0, std^2)`` draws from the trainer's RNG: a fresh start for a
        restart (the seed code started CMA-ES from N(0, 1) weights)."""
        return std * self._rng.randn(int(n))

    def spawn(self) -> CMAESTrainer:
        """A trainer with this one's config and device and a RandomState seeded by a draw
        from this one's: searches that run side by side (or in another process) each draw
        from their own, and the whole run stays reproducible from ``seed``."""
        seed = int(self._rng.randint(2**32, dtype=np.uint64))
        return CMAESTrainer(self.config, seed, self.device)

    @staticmethod
    def _evaluate(
        fitness_fn: Callable[[torch.Tensor], torch.Tensor], thetas: torch.Tensor, gen: int
    ) -> np.ndarray:
        out = fitness_fn(thetas)
        out = torch.as_tensor(out)
        n_cand = thetas.shape[0]
        if tuple(out.shape) != (n_cand,):
            raise ValueError(
                f"fitness_fn: expected an output of shape ({n_cand},) (C,) for thetas of shape "
                f"{tuple(thetas.shape)}, got {tuple(out.shape)} (generation {gen})"
            )
        return out.detach().to(device="cpu", dtype=torch.float64).numpy().copy()

    # ---------------------------------------------------------------- checkpointing
    def state_dict(self) -> dict[str, Any]:
        """The RNG state as plain Python types (JSON- and ``torch.load(weights_only)``-safe)."""
        _name, key, pos, has_gauss, gauss = self._rng.get_state(legacy=True)
        return {
            "seed": self.seed,
            "rng": {
                "bit_generator": "MT19937",
                "key": [int(k) for k in key],
                "pos": int(pos),
                "has_gauss": int(has_gauss),
                "gauss": float(gauss),
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the RNG from ``state_dict()``; the next ``optimize`` continues that run."""
        try:
            rng = state["rng"]
            key = np.asarray(rng["key"], dtype=np.uint32)
            rng_state = (
                "MT19937",
                key,
                int(rng["pos"]),
                int(rng["has_gauss"]),
                float(rng["gauss"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(
                "state: expected a dict from CMAESTrainer.state_dict() with keys 'seed' and "
                f"'rng' (bit_generator, key, pos, has_gauss, gauss), got {state!r:.200}"
            ) from exc
        if key.shape != (624,):
            raise ValueError(f"state['rng']['key']: expected 624 MT19937 words, got {key.shape}")
        self._rng.set_state(rng_state)
        self.seed = int(state.get("seed", self.seed))
