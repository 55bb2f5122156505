"""Fused CPU kernels for one tracked rollout step: the fast twin of
:meth:`bayes_policy_search.belief.TrackedPosterior.predict` and ``observe`` (thesis eq. 3.3,
BayesUpdate, in the whitened Sherman-Morrison form documented in :mod:`bayes_policy_search.belief`;
the torch ops there are the reference, and tests hold these kernels to them).

``predict`` needs, for every particle with history rows ``g_1 .. g_t`` and a new whitened
feature vector ``psi``:

    k_j = g_j^T psi,   a_j = k_j / d_j^2,
    quad = |psi|^2 - sum_j k_j a_j,   mean += sum_j k_j zeta_j,   g = psi - sum_j a_j g_j,

and the belief embedding needs ``probes^T g``. In batched torch ops that is two passes over
the ``t x D`` history of every particle (a ``bmm`` for ``k``, a ``baddbmm`` for ``g``), a
strided copy of ``g`` into the history and two dozen more small ops, per model and step.
:func:`history_step` does the products in one call, row by row (each row is read once and used
for its dot product and, still in L1, for its axpy), and writes ``g`` into its history row;
:func:`observe_step` does the rest of the update (``1 / d^2``, ``zeta``, the embedding
statistics) in a second. BENCHMARKS.md has what they gain, and why not more.

numba compiles the kernels on first use (3.4 s for all signatures here; cached on disk where
the package directory is writable). Without numba (:data:`AVAILABLE` False) the torch path is
used. The kernels run on one thread, so ``kernel="auto"`` takes them only when torch does too.
"""

from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps odd platforms going
    numba = None

AVAILABLE = numba is not None
"""Whether the fused kernels can run (numba is importable)."""

# reassociation lets LLVM vectorise the length-D loops (the dot products); results differ from
# the torch path by round-off only
_FASTMATH = {"reassoc", "contract", "nsz"}


def _history_step(
    hist, dinv2, zeta, t, psi, mean, quad, g, probes, pg, batch, active
):  # pragma: no cover
    """For each particle ``n`` of ``N = G * batch`` (group-major: group ``n // batch``, particle
    ``n % batch``), with ``k_j = hist[n, j] . psi[n]`` and ``a_j = k_j dinv2[n, j]`` over ``j < t``:

        quad[n] = max(|psi[n]|^2 - sum_j k_j a_j, 0),   mean[n] += sum_j k_j zeta[n, j],
        g[n] = psi[n] - sum_j a_j hist[n, j],           pg[n] = probes[group] g[n],

    and return ``max_n |psi[n]|^2`` over the active particles. ``active (batch,)`` bool, or
    empty for all: an inactive particle (an imagined episode that has ended) skips its history,
    as if it had none (``quad = |psi|^2``, ``mean`` unchanged, ``g = psi``): a finite
    prediction that nothing reads. All sums in float64; ``hist``, ``dinv2`` and ``g`` in the
    history dtype, everything else float64. Shapes: ``hist (N, H, D)``, ``dinv2 (N, H)``,
    ``zeta (N, H, M)``, ``psi (N, D)``, ``mean (N, M)`` (updated in place), ``quad (N,)``,
    ``g (N, D)``, ``probes (G, E, D)``, ``pg (N, E)``; ``E = 0`` skips the probes.
    """
    N, _, D = hist.shape
    M = zeta.shape[2]
    E = probes.shape[1]
    every = active.shape[0] == 0
    gs = np.empty(D)  # g[n] in float64 while it is built
    max_quad0 = 0.0
    for n in range(N):
        live = every or active[n % batch]
        p = psi[n]
        quad0 = 0.0
        for d in range(D):
            gs[d] = p[d]
            quad0 += p[d] * p[d]
        if live:
            max_quad0 = max(max_quad0, quad0)
        q = 0.0
        for j in range(t if live else 0):  # each row once: its dot product, then its axpy
            row = hist[n, j]
            k = 0.0
            for d in range(D):
                k += row[d] * p[d]
            a = k * dinv2[n, j]
            q += k * a
            for m in range(M):
                mean[n, m] += k * zeta[n, j, m]
            for d in range(D):
                gs[d] -= a * row[d]
        quad[n] = max(quad0 - q, 0.0)
        gn = g[n]
        for d in range(D):
            gn[d] = gs[d]
        for c in range(E):
            pr = probes[n // batch, c]
            s = 0.0
            for d in range(D):
                s += gs[d] * pr[d]
            pg[n, c] = s
    return max_quad0


def _observe_step(dinv2, zeta, t, quad, mean, y, pg, mean_acc, cov_acc):  # pragma: no cover
    """The bookkeeping of an update, in place, for each particle ``n``: ``d^-2 = 1 / (1 +
    quad[n])`` into ``dinv2[n, t]``, ``z_m = (y[n, m] - mean[n, m]) d^-2`` into ``zeta[n, t]``
    and, with ``K = mean_acc.shape[1] > 0``, the embedding statistics ``mean_acc[n, k] += sum_m
    z_m pg[n, m K + k]`` and ``cov_acc[n, k] += pg[n, M K + k]^2 d^-2``.

    Shapes: ``dinv2 (N, H)`` in the history dtype; ``zeta (N, H, M)``, ``quad (N,)``, ``mean`` and
    ``y (N, M)``, ``pg (N, M K + K)``, ``mean_acc`` and ``cov_acc (N, K)`` float64.
    """
    N, M = mean.shape
    K = mean_acc.shape[1]
    for n in range(N):
        d2 = 1.0 / (1.0 + quad[n])
        dinv2[n, t] = d2
        for m in range(M):
            zeta[n, t, m] = (y[n, m] - mean[n, m]) * d2
        for k in range(K):
            acc = 0.0
            for m in range(M):
                acc += zeta[n, t, m] * pg[n, m * K + k]
            mean_acc[n, k] += acc
            c = pg[n, M * K + k]
            cov_acc[n, k] += c * c * d2


if AVAILABLE:
    _jit = numba.njit(fastmath=_FASTMATH, boundscheck=False, cache=True, nogil=True)
    history_step = _jit(_history_step)
    observe_step = _jit(_observe_step)
else:  # pragma: no cover
    history_step = observe_step = None


def warm_up() -> None:
    """Compile :func:`history_step` and :func:`observe_step` for both history dtypes now (they
    compile on first use otherwise, inside the first timed generation)."""
    if not AVAILABLE:
        return
    for dtype in (np.float64, np.float32):
        hist = np.zeros((2, 3, 2), dtype)
        # g as a contiguous array and as a row of the history (a strided view)
        for g in (np.zeros((2, 2), dtype), hist[:, 2]):
            history_step(
                hist, np.zeros((2, 3), dtype), np.zeros((2, 3, 1)), 1, np.zeros((2, 2)),
                np.zeros((2, 1)), np.zeros(2), g, np.zeros((1, 1, 2)), np.zeros((2, 1)), 2,
                np.zeros(0, np.bool_),
            )  # fmt: skip
        for k in (0, 1):  # without and with the embedding statistics
            observe_step(
                np.zeros((2, 3), dtype), np.zeros((2, 3, 1)), 1, np.zeros(2), np.zeros((2, 1)),
                np.zeros((2, 1)), np.zeros((2, 2 * k)), np.zeros((2, k)), np.zeros((2, k)),
            )  # fmt: skip
