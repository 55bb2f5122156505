"""Exact Gaussian processes with SE-ARD kernels and moment matching, the model of PILCO.

Written in torch here, not taken from torchrl: its PILCO (0.15) pulls tensordict, botorch,
gpytorch, scipy and scikit-learn, its compiled extension fails to load against torch 2.13, and
it has no sparse subset and no deep PILCO.

References: Deisenroth & Rasmussen (2011), "PILCO: A model-based and data-efficient approach to
policy search" (cited "PILCO eq. N"); Deisenroth (2010), "Efficient reinforcement learning using
Gaussian processes", section 2.3 (cited "thesis sec. N"); Rasmussen & Williams (2006), "Gaussian
processes for machine learning" (cited "GPML eq. N").

Dimension names: N data points, E input dim (S + A for dynamics, S for the controller), O
outputs (one independent GP each), B a batch of Gaussian inputs, M kept training points.
Everything is float64.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = [
    "SEGaussianProcess",
    "fit_se_hyperparameters",
    "se_kernel",
    "se_moment_match",
    "se_pair_weights",
    "select_subset",
]

_JITTER = 1e-8


def se_kernel(X1: Tensor, X2: Tensor, lengthscales: Tensor, signal_var: Tensor) -> Tensor:
    """SE-ARD kernel of every output, ``k_a(x, x') = sf_a^2 exp(-|(x - x') / l_a|^2 / 2)``
    (PILCO eq. 6).

    Args:
        X1: (N1, E); X2: (N2, E); lengthscales: (O, E); signal_var: (O,) the ``sf_a^2``.
    Returns:
        (O, N1, N2).
    """
    a = X1[None] / lengthscales[:, None]  # (O, N1, E)
    b = X2[None] / lengthscales[:, None]  # (O, N2, E)
    sq = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2.0 * a @ b.transpose(-1, -2)
    return signal_var[:, None, None] * torch.exp(-0.5 * sq.clamp_min(0.0))


def _gram_cholesky(
    X: Tensor, lengthscales: Tensor, signal_var: Tensor, noise_var: Tensor
) -> Tensor:
    """Cholesky factor of ``K_a + sn_a^2 I`` (the noisy Gram matrix of GPML eq. 2.21): (O, N, N)."""
    K = se_kernel(X, X, lengthscales, signal_var)
    eye = torch.eye(X.shape[0], dtype=X.dtype, device=X.device)
    K = K + (noise_var[:, None, None] + _JITTER * signal_var[:, None, None]) * eye
    return torch.linalg.cholesky(K)


def _negative_log_marginal_likelihood(
    X: Tensor, Y: Tensor, log_ls: Tensor, log_sf: Tensor, log_sn: Tensor
) -> Tensor:
    """Sum over outputs of ``y^T K_y^-1 y / 2 + log|K_y| / 2 + N log(2 pi) / 2`` (GPML eq. 2.30)."""
    L = _gram_cholesky(X, torch.exp(log_ls), torch.exp(2 * log_sf), torch.exp(2 * log_sn))
    alpha = torch.cholesky_solve(Y.T[:, :, None], L)  # (O, N, 1)
    fit = 0.5 * (Y.T[:, :, None] * alpha).sum()
    logdet = torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum()
    return fit + logdet + 0.5 * Y.numel() * math.log(2 * math.pi)


def _hyperparameter_curb(
    X: Tensor, log_ls: Tensor, log_sf: Tensor, log_sn: Tensor, *, ls_ratio: float, max_snr: float
) -> Tensor:
    """Soft walls on the hyperparameters, the penalty of Deisenroth's pilco-matlab ``hypCurb``:
    ``sum(((log l - log std(x)) / log(ls_ratio))^30) + sum(((log sf - log sn) / log(max_snr))^30)``,
    about 0 inside ``l < ls_ratio * std(x)`` and ``sf / sn < max_snr`` and steep outside."""
    p = 30
    log_std = torch.log(X.std(0).clamp_min(1e-6))
    ls_term = (((log_ls - log_std) / math.log(ls_ratio)) ** p).sum()
    snr_term = (((log_sf - log_sn) / math.log(max_snr)) ** p).sum()
    return 0.1 * (ls_term + snr_term)


def fit_se_hyperparameters(
    X: Tensor,
    Y: Tensor,
    *,
    iterations: int = 100,
    init: tuple[Tensor, Tensor, Tensor] | None = None,
    ls_ratio: float = 100.0,
    max_snr: float = 500.0,
) -> tuple[Tensor, Tensor, Tensor]:
    """Hyperparameters of O independent SE-ARD GPs maximising the log marginal likelihood
    (GPML eq. 2.30, plus the ``hypCurb`` walls), by L-BFGS in float64.

    Args:
        X: (N, E) inputs; Y: (N, O) targets; iterations: L-BFGS iterations;
        init: (log_ls (O, E), log_sf (O,), log_sn (O,)) to start from; None: length-scales the
        inputs' std, sf the targets' std, sn a tenth of it.
    Returns:
        (log_ls (O, E), log_sf (O,), log_sn (O,)), detached.
    """
    X, Y = X.detach().double(), Y.detach().double()
    N, O = Y.shape
    if init is None:
        std_x = X.std(0).clamp_min(1e-3) if N > 1 else torch.ones_like(X[0])
        std_y = Y.std(0).clamp_min(1e-4) if N > 1 else torch.ones_like(Y[0])
        init = (
            torch.log(std_x).expand(O, -1),
            torch.log(std_y),
            torch.log(std_y / 10),
        )
    params = [p.detach().clone().double().requires_grad_(True) for p in init]
    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=iterations, history_size=20, line_search_fn="strong_wolfe"
    )

    def closure() -> Tensor:
        opt.zero_grad()
        loss = _negative_log_marginal_likelihood(X, Y, *params) / N
        loss = loss + _hyperparameter_curb(X, *params, ls_ratio=ls_ratio, max_snr=max_snr)
        if torch.isfinite(loss):
            loss.backward()
        return loss

    if iterations > 0:
        try:
            opt.step(closure)
        except torch.linalg.LinAlgError:  # an ill-conditioned line-search trial: keep the best
            pass
    out = tuple(p.detach() for p in params)
    if not all(torch.isfinite(p).all() for p in out):
        out = tuple(p.detach().clone().double() for p in init)
    return out  # type: ignore[return-value]


def select_subset(
    X: Tensor,
    M: int,
    *,
    method: str = "greedy",
    lengthscales: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Indices (M,) of a subset of the N rows of ``X`` (all of them when N <= M), sorted.

    ``"random"``: uniformly without replacement. ``"greedy"``: the pivots of a pivoted Cholesky
    factorisation of the SE kernel with ``lengthscales`` (E,) and unit signal variance, i.e.
    each next point is the one the chosen ones explain least (largest conditional variance);
    a subset of data (no pseudo-inputs, no FITC): the GP is then exact on it.
    """
    N = X.shape[0]
    if M >= N:
        return torch.arange(N)
    if method == "random":
        return torch.randperm(N, generator=generator)[:M].sort().values
    if method != "greedy":
        raise ValueError(f"subset method must be 'random' or 'greedy', received {method!r}")
    if lengthscales is None:
        lengthscales = X.std(0).clamp_min(1e-3)
    Z = (X / lengthscales).double()
    var = torch.ones(N, dtype=Z.dtype)  # k(x, x) = 1 minus what the chosen points explain
    G = torch.zeros(M, N, dtype=Z.dtype)  # rows of the partial Cholesky factor
    chosen = torch.zeros(M, dtype=torch.long)
    first = int(torch.randint(N, (1,), generator=generator)) if generator is not None else 0
    for j in range(M):
        i = first if j == 0 else int(torch.argmax(var))
        chosen[j] = i
        k = torch.exp(-0.5 * ((Z - Z[i]) ** 2).sum(-1))  # (N,)
        g = (k - G[:j, i] @ G[:j]) / torch.sqrt(var[i].clamp_min(1e-12))
        G[j] = g
        var = (var - g * g).clamp_min(0.0)
        var[chosen[: j + 1]] = -1.0
    return chosen.sort().values


class _WeightedExpSum(torch.autograd.Function):
    """``s_bp = sum_ij W_pij exp(left_bpi . right_bpj)``: the contraction of PILCO's Q matrices
    (eqs. 20-23) without keeping Q, its exponent and the product in the autograd graph."""

    @staticmethod
    def forward(ctx, left: Tensor, right: Tensor, W: Tensor) -> Tensor:  # type: ignore[override]
        G = torch.exp(left @ right.transpose(-1, -2)) * W  # (B, P, N, N)
        ctx.save_for_backward(left, right, G)
        return G.sum((-1, -2))

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, Tensor, None]:  # type: ignore[override]
        left, right, G = ctx.saved_tensors
        G = G * grad[..., None, None]
        return G @ right, G.transpose(-1, -2) @ left, None


def se_pair_weights(beta: Tensor, iK: Tensor | None = None) -> Tensor:
    """``W_ab = beta_a beta_b^T`` for the pairs ``a <= b`` (``torch.triu_indices`` order), less
    ``iK_a`` where ``a = b`` and ``iK`` is given: ``sum(Q_ab * W_ab)`` is the second moment of
    :func:`se_moment_match`. beta: (O, N); iK: (O, N, N). Returns (P, N, N), P = O (O + 1) / 2."""
    ia, ib = torch.triu_indices(beta.shape[0], beta.shape[0], device=beta.device)
    W = beta[ia, :, None] * beta[ib, None, :]
    if iK is not None:
        W = W - torch.where((ia == ib)[:, None, None], iK[ia], 0.0)
    return W


def se_moment_match(
    m: Tensor,
    S: Tensor,
    X: Tensor,
    beta: Tensor,
    lengthscales: Tensor,
    signal_var: Tensor,
    iK: Tensor | None = None,
    pair_weights: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact first and second moments of ``f(x)``, ``x ~ N(m, S)``, for O SE-kernel GPs
    (PILCO eqs. 14-23; Deisenroth thesis sec. 2.3).

    With ``iK`` the GP is random: the variance includes the expected posterior variance
    ``sf_a^2 - tr(iK_a Q_aa)`` (the dynamics, PILCO eq. 17/23). Without it only the posterior
    mean function ``f_a(x) = k_a(x, X) beta_a`` is propagated: the deterministic GP of PILCO's
    RBF controller. Measurement noise is not added (the caller adds it).

    Args:
        m: (B, E) input means; S: (B, E, E) input covariances;
        X: (N, E) training inputs; beta: (O, N), ``beta_a = (K_a + sn_a^2 I)^-1 y_a`` (PILCO
        eq. 7); lengthscales: (O, E); signal_var: (O,); iK: (O, N, N) ``(K_a + sn_a^2 I)^-1``;
        pair_weights: :func:`se_pair_weights` of ``beta, iK`` if already computed.
    Returns:
        mean (B, O), covariance (B, O, O), input-output covariance ``cov[x, f(x)]`` (B, E, O).
    """
    B, E = m.shape
    O = beta.shape[0]
    eye = torch.eye(E, dtype=m.dtype, device=m.device)
    nu = X[None] - m[:, None]  # (B, N, E)  nu_i = x_i - m
    lam = lengthscales**2  # (O, E)  diagonal of Lambda_a
    iL = 1.0 / lam  # (O, E)  diagonal of Lambda_a^-1

    # --- mean: q_ai = sf_a^2 |S Lambda_a^-1 + I|^-1/2 exp(-nu_i^T (S + Lambda_a)^-1 nu_i / 2),
    # mu_a = beta_a^T q_a (PILCO eqs. 14-15)
    SL = S[:, None] + torch.diag_embed(lam)[None]  # (B, O, E, E)  S + Lambda_a
    L = torch.linalg.cholesky(SL)
    t = torch.cholesky_solve(nu.transpose(-1, -2)[:, None].expand(B, O, E, -1), L)  # (B,O,E,N)
    quad = (nu.transpose(-1, -2)[:, None] * t).sum(-2)  # (B, O, N)
    # |S Lambda^-1 + I| = |S + Lambda| / |Lambda|
    logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1) - torch.log(lam).sum(-1)
    q = (
        signal_var[:, None] * torch.exp(-0.5 * logdet)[..., None] * torch.exp(-0.5 * quad)
    )  # (B, O, N)
    bq = beta[None] * q  # (B, O, N)
    mean = bq.sum(-1)  # (B, O)

    # --- input-output covariance: cov[x, f_a] = S (S + Lambda_a)^-1 sum_i beta_ai q_ai nu_i
    # (PILCO sec. 2.2, needed by eqs. 11-12)
    io = torch.einsum("bij,boj->bio", S, (t * bq[:, :, None, :]).sum(-1))  # (B, E, O)

    # --- covariance: E[f_a f_b] = beta_a^T Q_ab beta_b with
    # Q_ab,ij = k_a(x_i, m) k_b(x_j, m) |R|^-1/2 exp(z_ij^T R^-1 S z_ij / 2),
    # R = S (Lambda_a^-1 + Lambda_b^-1) + I, z_ij = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j
    # (PILCO eqs. 20-22). Only pairs a <= b (Q_ba = Q_ab^T). log Q_ab is a row term + a
    # column term + zeta_a^T R^-1 S zeta_b, all three in one matmul of augmented vectors.
    ia, ib = torch.triu_indices(O, O, device=m.device)  # (P,) pairs
    P = ia.shape[0]
    log_k = torch.log(signal_var)[None, :, None] - 0.5 * (nu[:, None] ** 2 * iL[None, :, None]).sum(
        -1
    )  # (B, O, N)  log k_a(x_i, m)
    zeta = nu[:, None] * iL[None, :, None]  # (B, O, N, E)  Lambda_a^-1 nu_i
    D = iL[ia] + iL[ib]  # (P, E)
    R = S[:, None] * D[None, :, None, :] + eye  # (B, P, E, E)  S diag(D) + I
    RS = torch.linalg.solve(R, S[:, None].expand(B, P, E, E))  # R^-1 S, symmetric
    logdet_R = torch.linalg.slogdet(R)[1]  # (B, P)
    za, zb = zeta[:, ia], zeta[:, ib]  # (B, P, N, E)
    za_RS = za @ RS
    row = log_k[:, ia] + 0.5 * (za_RS * za).sum(-1) - 0.5 * logdet_R[..., None]  # (B, P, N)
    col = log_k[:, ib] + 0.5 * ((zb @ RS) * zb).sum(-1)  # (B, P, N)
    one = torch.ones_like(row)[..., None]
    left = torch.cat([za_RS, row[..., None], one], -1)  # (B, P, N, E + 2)
    right = torch.cat([zb, one, col[..., None]], -1)
    if pair_weights is None:
        pair_weights = se_pair_weights(beta, iK)
    # sum_ij Q_ij W_ij: E[f_a f_b], plus on a = b the expected variance
    # E[var f_a] = sf_a^2 - tr(iK_a Q_aa) (PILCO eq. 23) when iK is given
    if pair_weights.requires_grad:  # the controller's beta: let autograd see W
        Q = torch.exp(left @ right.transpose(-1, -2))  # (B, P, N, N)
        second = (Q * pair_weights).sum((-1, -2))  # (B, P)
    else:
        second = _WeightedExpSum.apply(left, right, pair_weights)  # (B, P)
    if iK is not None:
        second = second + torch.where(ia == ib, signal_var[ia], 0.0)
    cov = torch.zeros(B, O, O, dtype=m.dtype, device=m.device)
    cov = cov.index_put((torch.arange(B)[:, None], ia[None], ib[None]), second)
    cov = cov.index_put((torch.arange(B)[:, None], ib[None], ia[None]), second)
    cov = cov - mean[:, :, None] * mean[:, None, :]  # PILCO eq. 17
    return mean, cov, io


class SEGaussianProcess(nn.Module):
    """O independent exact GPs with SE-ARD kernels on shared inputs (PILCO section 2.1).

    Built from training data and hyperparameters; the Cholesky solves are done once here.
    ``state_dict()`` holds plain tensors; :meth:`from_state_dict` rebuilds the model.

    Args:
        X: (N, E) inputs; Y: (N, O) targets; log_ls: (O, E) log length-scales; log_sf: (O,) log
        signal std; log_sn: (O,) log noise std.
    """

    def __init__(self, X: Tensor, Y: Tensor, log_ls: Tensor, log_sf: Tensor, log_sn: Tensor):
        super().__init__()
        X, Y = X.detach().double(), Y.detach().double()
        if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0]:
            raise ValueError(
                f"GP data must be X (N, E) and Y (N, O), received {tuple(X.shape)} and "
                f"{tuple(Y.shape)}"
            )
        O, E = Y.shape[1], X.shape[1]
        if log_ls.shape != (O, E) or log_sf.shape != (O,) or log_sn.shape != (O,):
            raise ValueError(
                f"GP hyperparameters must be log_ls ({O}, {E}), log_sf ({O},), log_sn ({O},), "
                f"received {tuple(log_ls.shape)}, {tuple(log_sf.shape)}, {tuple(log_sn.shape)}"
            )
        self.register_buffer("X", X)
        self.register_buffer("Y", Y)
        self.register_buffer("log_ls", log_ls.detach().double())
        self.register_buffer("log_sf", log_sf.detach().double())
        self.register_buffer("log_sn", log_sn.detach().double())
        L = _gram_cholesky(X, self.lengthscales, self.signal_var, self.noise_var)
        eye = torch.eye(X.shape[0], dtype=X.dtype).expand(O, -1, -1)
        self.register_buffer("iK", torch.cholesky_solve(eye, L), persistent=False)  # (O, N, N)
        self.register_buffer(
            "beta", torch.cholesky_solve(Y.T[:, :, None], L)[..., 0], persistent=False
        )  # (O, N)  PILCO eq. 7
        self.register_buffer(
            "pair_weights", se_pair_weights(self.beta, self.iK), persistent=False
        )  # (P, N, N)

    @classmethod
    def fit(
        cls,
        X: Tensor,
        Y: Tensor,
        *,
        iterations: int = 100,
        max_points: int | None = None,
        subset: str = "greedy",
        generator: torch.Generator | None = None,
        init: tuple[Tensor, Tensor, Tensor] | None = None,
    ) -> SEGaussianProcess:
        """Fit hyperparameters by the log marginal likelihood and condition on the data.

        Beyond ``max_points`` rows, hyperparameters are fitted on a random subset of that size
        and the GP is conditioned on a subset chosen by ``subset`` (see :func:`select_subset`).
        """
        X, Y = X.detach().double(), Y.detach().double()
        idx = torch.arange(X.shape[0])
        if max_points is not None and X.shape[0] > max_points:
            idx = select_subset(X, max_points, method="random", generator=generator)
        log_ls, log_sf, log_sn = fit_se_hyperparameters(
            X[idx], Y[idx], iterations=iterations, init=init
        )
        if max_points is not None and X.shape[0] > max_points and subset != "random":
            # one kernel for all outputs: each input's shortest length-scale over the outputs
            ls = torch.exp(log_ls).min(0).values
            idx = select_subset(X, max_points, method=subset, lengthscales=ls, generator=generator)
        return cls(X[idx], Y[idx], log_ls, log_sf, log_sn)

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> SEGaussianProcess:
        """Rebuild from :meth:`state_dict` (data and hyperparameters)."""
        return cls(state["X"], state["Y"], state["log_ls"], state["log_sf"], state["log_sn"])

    @property
    def lengthscales(self) -> Tensor:
        """(O, E)"""
        return torch.exp(self.log_ls)

    @property
    def signal_var(self) -> Tensor:
        """(O,) ``sf_a^2``"""
        return torch.exp(2 * self.log_sf)

    @property
    def noise_var(self) -> Tensor:
        """(O,) ``sn_a^2``"""
        return torch.exp(2 * self.log_sn)

    def predict(self, x: Tensor, *, noise: bool = True) -> tuple[Tensor, Tensor]:
        """Posterior mean and variance at deterministic inputs (PILCO eqs. 7-8).

        Args:
            x: (n, E). noise: add the noise variance ``sn_a^2``.
        Returns:
            mean (n, O), variance (n, O).
        """
        k = se_kernel(x.double(), self.X, self.lengthscales, self.signal_var)  # (O, n, N)
        mean = (k @ self.beta[:, :, None])[..., 0].T
        var = self.signal_var[:, None] - ((k @ self.iK) * k).sum(-1)
        if noise:
            var = var + self.noise_var[:, None]
        return mean, var.T.clamp_min(0.0)

    def moment_match(
        self, m: Tensor, S: Tensor, *, noise: bool = True
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Moments of the prediction at ``x ~ N(m, S)``, see :func:`se_moment_match`.

        Args:
            m: (B, E); S: (B, E, E). noise: add ``sn_a^2`` to the variances.
        Returns:
            mean (B, O), covariance (B, O, O), ``cov[x, y]`` (B, E, O).
        """
        mean, cov, io = se_moment_match(
            m, S, self.X, self.beta, self.lengthscales, self.signal_var, self.iK, self.pair_weights
        )
        if noise:
            cov = cov + torch.diag(self.noise_var)
        return mean, cov, io
