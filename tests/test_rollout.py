from __future__ import annotations

import pytest
import torch

from bayes_policy_search import kernels
from bayes_policy_search.belief import TrackedPosterior
from bayes_policy_search.belief_embedding import BeliefEmbedding
from bayes_policy_search.models import BLRRegressor, blr
from bayes_policy_search.policy import MLPPolicy
from bayes_policy_search.rollout import RolloutEngine

f64 = torch.float64
S, A = 2, 1


def _fitted_models(shared=False, seed=0, linear=False):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(60, S + A, generator=g, dtype=f64)
    s_next = (
        x[:, :S] + 0.1 * torch.sin(x[:, 1:3]) + 0.05 * torch.randn(60, S, generator=g, dtype=f64)
    )
    r = -(x[:, :1] ** 2) + 0.1 * torch.randn(60, 1, generator=g, dtype=f64)
    dyn = BLRRegressor(S + A, S, 12, delta=True, shared_covariance=shared, seed=seed, linear=linear)
    dyn.fit(x, s_next, iterations=10)
    rew = BLRRegressor(S + A, 1, 9, seed=seed + 1, linear=linear)
    rew.fit(x, r, iterations=10)
    return dyn, rew


def _policy(belief_dim, seed=0):
    return MLPPolicy(
        S,
        A,
        torch.tensor([-2.0]),
        torch.tensor([2.0]),
        belief_dim=belief_dim,
        hidden=(5,),
        generator=torch.Generator().manual_seed(seed),
    )


def _reference(
    dyn, rew, policy, emb, theta, s0, noise, H, gamma, track, optimism=None, aleatoric=True
):
    """A slow, obvious rollout: one particle at a time, Cholesky posteriors via blr.update.
    ``optimism = (beta, cap)``: each reward ``r`` plus ``max(0, min(beta sd, cap - r))``, sd
    the epistemic sd of the particle's reward posterior (BPSConfig.reward_optimism).
    ``aleatoric=False``: draws from the predictive without the noise variance
    (BPSConfig.imagined_noise = "epistemic")."""
    policy = _policy(policy.belief_dim)
    policy.set_flat(theta)
    out = []
    for p in range(s0.shape[0]):
        posts = [dyn.posterior, rew.posterior]
        w0 = [blr.posterior_mean(q) for q in posts]
        a0inv = [torch.cholesky_inverse(q.chol) for q in posts]
        s = s0[p]
        ret = 0.0
        for t in range(H):
            e = None
            if emb is not None:
                pre = torch.zeros(emb.dim, dtype=f64)
                for i, q in enumerate(posts):
                    dw = (blr.posterior_mean(q) - w0[i]).reshape(-1)
                    pre = pre + dw @ emb.mean_proj[i]
                    if t > 0 and track:
                        diff = a0inv[i] - torch.cholesky_inverse(q.chol)  # (G, D, D)
                        d = emb.cov_dirs[i]  # (G, D, K)
                        red = torch.einsum("gdk,gde,gek->gk", d, diff, d)
                        red = red / a0inv[i].diagonal(dim1=-2, dim2=-1).sum(-1)[:, None]
                        pre = pre + red.reshape(-1) @ emb.cov_proj[i]
                e = torch.tanh(pre)
            a = policy(s, e)
            x = torch.cat([s, a])
            new_posts = []
            # dynamics
            phi = dyn.phi(dyn.normalize_inputs(x))  # (G, D)
            mean, var = blr.predict(posts[0], phi.unsqueeze(-2), include_noise=aleatoric)
            y = mean[:, 0] + var.sqrt() * noise.dynamics[t, :, p]  # (G, M)
            new_posts.append(blr.update(posts[0], phi, y) if track else posts[0])
            s_next = dyn.outputs(x, dyn.ungrouped(y))
            phi_r = rew.phi(rew.normalize_inputs(x))
            mean_r, var_r = blr.predict(posts[1], phi_r.unsqueeze(-2), include_noise=aleatoric)
            y_r = mean_r[:, 0] + var_r.sqrt() * noise.reward[t, :, p]
            new_posts.append(blr.update(posts[1], phi_r, y_r) if track else posts[1])
            r = rew.outputs(x, rew.ungrouped(y_r))[0]
            if optimism is not None:
                beta, cap = optimism
                _, var_epi = blr.predict(posts[1], phi_r.unsqueeze(-2), include_noise=False)
                sd = float(var_epi.detach().sqrt()) * float(rew.y_std)
                r = r + max(0.0, min(beta * sd, cap - float(r)))
            ret = ret + gamma**t * r
            posts = new_posts
            s = s_next
        out.append(ret)
    return torch.stack(out).mean()


@pytest.mark.parametrize("kernel", ["fused", "torch"])
@pytest.mark.parametrize("track", [True, False])
@pytest.mark.parametrize("belief_input", [True, False])
@pytest.mark.parametrize(
    ("shared", "linear"), [(False, False), (True, False), (False, True), (True, True)]
)
def test_batched_engine_equals_per_particle_loop(track, belief_input, shared, linear, kernel):
    dyn, rew = _fitted_models(shared, linear=linear)
    K = 3 if belief_input else 0
    policy = _policy(K)
    emb = BeliefEmbedding([dyn, rew], 3, torch.Generator().manual_seed(5)) if K else None
    H, P, C = 6, 4, 3
    eng = RolloutEngine(
        dyn, policy, horizon=H, gamma=0.9, reward_model=rew, embedding=emb, track_belief=track,
        kernel=kernel,
    )  # fmt: skip
    gen = torch.Generator().manual_seed(1)
    thetas = torch.randn(C, policy.num_params, generator=gen, dtype=f64)
    s0 = torch.randn(P, S, generator=gen, dtype=f64)
    noise = eng.draw_noise(P, gen)
    res = eng.evaluate(thetas, s0, noise)
    for c in range(C):
        ref = _reference(dyn, rew, policy, emb, thetas[c], s0, noise, H, 0.9, track)
        torch.testing.assert_close(res.returns[c], ref, rtol=1e-10, atol=1e-10)


def _belief_input_case(spread):
    """Fitted models, a policy with belief input, 3 candidates, 4 start states ``spread``
    times a standard normal, and the engine's keyword arguments (H = 6, gamma = 0.9)."""
    dyn, rew = _fitted_models()
    policy = _policy(3)
    emb = BeliefEmbedding([dyn, rew], 3, torch.Generator().manual_seed(5))
    gen = torch.Generator().manual_seed(1)
    thetas = torch.randn(3, policy.num_params, generator=gen, dtype=f64)
    s0 = spread * torch.randn(4, S, generator=gen, dtype=f64)
    kw = {"horizon": 6, "gamma": 0.9, "reward_model": rew, "embedding": emb}
    return dyn, rew, policy, emb, thetas, s0, kw


@pytest.mark.parametrize("kernel", ["fused", "torch"])
@pytest.mark.parametrize("track", [True, False])
def test_epistemic_noise_equals_per_particle_loop(track, kernel):
    """BPSConfig.imagined_noise = "epistemic": the engine's draws without the noise variance
    against the slow loop's, and different from the whole predictive's."""
    dyn, rew, policy, emb, thetas, s0, kw = _belief_input_case(1.0)
    H, P, C = kw["horizon"], s0.shape[0], thetas.shape[0]
    eng = RolloutEngine(dyn, policy, track_belief=track, kernel=kernel, aleatoric=False, **kw)
    noise = eng.draw_noise(P, torch.Generator().manual_seed(7))
    res = eng.evaluate(thetas, s0, noise, record=True)
    for c in range(C):
        ref = _reference(
            dyn, rew, policy, emb, thetas[c], s0, noise, H, 0.9, track, aleatoric=False
        )
        torch.testing.assert_close(res.returns[c], ref, rtol=1e-10, atol=1e-10)
    full = RolloutEngine(dyn, policy, track_belief=track, kernel=kernel, **kw)
    base = full.evaluate(thetas, s0, noise, record=True)
    # the first step, from the same states and actions: the same draws, scaled down by
    # sqrt(quad / (1 + quad)) about the same predictive mean
    torch.testing.assert_close(res.actions[:, :, 0], base.actions[:, :, 0])
    for c in range(C):
        mean0, _ = dyn.predict(torch.cat([s0, res.actions[c, :, 0]], -1))
        small = (res.states[c, :, 1] - mean0).abs()
        assert bool((small < (base.states[c, :, 1] - mean0).abs()).all())


@pytest.mark.parametrize("kernel", ["fused", "torch"])
@pytest.mark.parametrize("track", [True, False])
def test_reward_optimism_equals_per_particle_loop(track, kernel):
    """BPSConfig.reward_optimism: the engine's optimistic rewards against the slow loop, with
    a cap that binds for some particles and steps and not for others."""
    dyn, rew, policy, emb, thetas, s0, kw = _belief_input_case(2.0)  # off the data: larger sd
    H, P, C = kw["horizon"], s0.shape[0], thetas.shape[0]
    gen = torch.Generator().manual_seed(7)
    plain = RolloutEngine(dyn, policy, track_belief=track, kernel=kernel, **kw)
    noise = plain.draw_noise(P, gen)
    base = plain.evaluate(thetas, s0, noise, record=True)
    cap = float(base.rewards.median())
    eng = RolloutEngine(
        dyn, policy, track_belief=track, kernel=kernel, reward_optimism=(2.0, cap), **kw
    )
    res = eng.evaluate(thetas, s0, noise, record=True)
    for c in range(C):
        ref = _reference(dyn, rew, policy, emb, thetas[c], s0, noise, H, 0.9, track, (2.0, cap))
        torch.testing.assert_close(res.returns[c], ref, rtol=1e-10, atol=1e-10)
    # the bonus never changes the imagined states (the posteriors observe the drawn reward),
    # never lowers a reward, lifts none past the cap, and does lift some
    torch.testing.assert_close(res.states, base.states, rtol=0, atol=0)
    bonus = res.rewards - base.rewards
    assert bool((bonus >= 0).all())
    assert bool((res.rewards <= torch.clamp(base.rewards, min=cap) + 1e-12).all())
    assert bool((bonus > 1e-6).any()) and bool((bonus == 0).any())


def test_reward_optimism_rejects_a_known_reward_and_bad_values():
    dyn, rew = _fitted_models()
    policy = _policy(0)
    known = lambda s, a, s2: -(s**2).sum(-1)  # noqa: E731
    with pytest.raises(ValueError, match="reward_optimism needs a learned reward_model"):
        RolloutEngine(dyn, policy, horizon=2, gamma=0.9, reward_fn=known, reward_optimism=(1, 0))
    with pytest.raises(ValueError, match="reward_optimism needs"):
        RolloutEngine(dyn, policy, horizon=2, gamma=0.9, reward_model=rew, reward_optimism=(-1, 0))
    with pytest.raises(ValueError, match="cap must be finite"):
        RolloutEngine(
            dyn, policy, horizon=2, gamma=0.9, reward_model=rew, reward_optimism=(1, float("nan"))
        )


def test_tracking_off_equals_fixed_posterior_predictions():
    dyn, rew = _fitted_models()
    policy = _policy(0)
    eng = RolloutEngine(
        dyn, policy, horizon=5, gamma=1.0, reward_model=rew, track_belief=False, sample_reward=False
    )
    gen = torch.Generator().manual_seed(2)
    theta = torch.randn(1, policy.num_params, generator=gen, dtype=f64)
    s0 = torch.randn(3, S, generator=gen, dtype=f64)
    noise = eng.draw_noise(3, gen)
    res = eng.evaluate(theta, s0, noise, record=True)
    policy.set_flat(theta[0])
    for t in range(5):
        s = res.states[0, :, t]
        a = policy(s)
        mean, var = dyn.predict(torch.cat([s, a], -1))
        expect = mean + var.sqrt() * noise.dynamics[t, :, :, 0].T
        torch.testing.assert_close(res.states[0, :, t + 1], expect)
        torch.testing.assert_close(
            res.rewards[0, :, t], rew.predict(torch.cat([s, a], -1))[0][:, 0]
        )


def test_one_tracked_step_equals_refit_with_the_hypothetical_point():
    dyn, _ = _fitted_models()
    g = torch.Generator().manual_seed(3)
    x = torch.randn(4, S + A, generator=g, dtype=f64)
    tp = TrackedPosterior(dyn, 4, capacity=2)
    pred = tp.predict(tp.features(x))
    y = tp.sample(pred, torch.randn(pred.mean.shape, generator=g, dtype=f64))
    tp.observe(pred, y)
    x2 = torch.randn(4, S + A, generator=g, dtype=f64)
    pred2 = tp.predict(tp.features(x2))
    m2, q2 = pred2.mean, pred2.quad
    for b in range(4):
        refit = blr.update(dyn.posterior, dyn.phi(dyn.normalize_inputs(x[b])), y[:, b])
        phi2 = dyn.phi(dyn.normalize_inputs(x2[b])).unsqueeze(-2)
        mr, vr = blr.predict(refit, phi2)
        torch.testing.assert_close(m2[:, b], mr[:, 0])
        torch.testing.assert_close(dyn.noise_var * (1 + q2[:, b]), vr[:, 0])


def test_common_random_numbers_duplicate_candidate_identical_fitness():
    dyn, rew = _fitted_models()
    policy = _policy(3)
    emb = BeliefEmbedding([dyn, rew], 3, torch.Generator().manual_seed(0))
    eng = RolloutEngine(dyn, policy, horizon=8, gamma=0.99, reward_model=rew, embedding=emb)
    gen = torch.Generator().manual_seed(4)
    th = torch.randn(3, policy.num_params, generator=gen, dtype=f64)
    thetas = torch.stack([th[0], th[1], th[0], th[2]])
    res = eng.evaluate(thetas, torch.randn(5, S, generator=gen, dtype=f64), eng.draw_noise(5, gen))
    assert res.returns[0] == res.returns[2]
    assert res.returns[0] != res.returns[1]


def test_embedding_identical_for_identical_posteriors_changes_after_update_bounded():
    dyn, rew = _fitted_models()
    emb = BeliefEmbedding([dyn, rew], 4, torch.Generator().manual_seed(0))
    beliefs = [TrackedPosterior(m, 3, capacity=1) for m in (dyn, rew)]
    e0 = emb(beliefs)
    assert torch.equal(e0, torch.zeros(3, 4, dtype=f64))
    g = torch.Generator().manual_seed(1)
    x = torch.randn(3, S + A, generator=g, dtype=f64)
    x[1] = x[0]
    for b in beliefs:
        pred = b.predict(b.features(x))
        b.observe(pred, pred.mean + 3.0)
    e1 = emb(beliefs)
    assert torch.equal(e1[0], e1[1])
    assert not torch.allclose(e1[0], e0[0])
    assert (e1.abs() < 1).all()


def test_engine_rejects_bad_arguments():
    dyn, rew = _fitted_models()
    policy = _policy(0)
    with pytest.raises(ValueError, match="horizon"):
        RolloutEngine(dyn, policy, horizon=0, gamma=0.9, reward_model=rew)
    with pytest.raises(ValueError, match="exactly one"):
        RolloutEngine(dyn, policy, horizon=3, gamma=0.9)
    with pytest.raises(ValueError, match="belief_dim"):
        RolloutEngine(dyn, _policy(2), horizon=3, gamma=0.9, reward_model=rew)
    with pytest.raises(ValueError, match="dtype"):
        RolloutEngine(dyn, policy, horizon=3, gamma=0.9, reward_model=rew, dtype=torch.float16)
    with pytest.raises(ValueError, match="kernel must be"):
        RolloutEngine(dyn, policy, horizon=3, gamma=0.9, reward_model=rew, kernel="numba")
    with pytest.raises(ValueError, match=r"CPU only.*kernel='torch'"):
        RolloutEngine(dyn, policy, horizon=3, gamma=0.9, reward_model=rew, kernel="fused",
                      device="cuda")  # fmt: skip
    eng = RolloutEngine(dyn, policy, horizon=3, gamma=0.9, reward_model=rew)
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="thetas"):
        eng.evaluate(
            torch.zeros(2, 3, dtype=f64), torch.zeros(4, S, dtype=f64), eng.draw_noise(4, gen)
        )
    with pytest.raises(ValueError, match="start_states"):
        eng.evaluate(
            torch.zeros(2, policy.num_params, dtype=f64),
            torch.zeros(4, 5, dtype=f64),
            eng.draw_noise(4, gen),
        )


@pytest.mark.parametrize("linear", [False, True])
@pytest.mark.parametrize("kernel", ["fused", "torch"])
def test_tracked_posterior_many_updates_equal_cholesky_updates_and_dense_belief(kernel, linear):
    from bayes_policy_search.belief import DenseBelief

    dyn, _rew = _fitted_models(shared=True, linear=linear)
    emb = BeliefEmbedding([dyn], 3, torch.Generator().manual_seed(2))
    B, T = 3, 40
    tp = TrackedPosterior(dyn, B, capacity=T, kernel=kernel)
    dense = [DenseBelief(dyn) for _ in range(B)]
    emb([tp])  # registers the embedding statistics before the first update
    g = torch.Generator().manual_seed(9)
    for _ in range(T):
        x = torch.randn(B, S + A, generator=g, dtype=f64)
        y = torch.randn(1, B, S, generator=g, dtype=f64)  # (G=1, B, M=S)
        tp.observe(tp.predict(tp.features(x)), y)
        for b in range(B):
            dense[b].observe_raw(x[b], y[0, b])
    xq = torch.randn(B, S + A, generator=g, dtype=f64)
    pred = tp.predict(tp.features(xq))
    e_tracked = emb([tp])
    for b in range(B):
        m, v = blr.predict(dense[b].post, dyn.phi(dyn.normalize_inputs(xq[b])).unsqueeze(-2))
        torch.testing.assert_close(pred.mean[:, b], m[:, 0], rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(
            dyn.noise_var * (1 + pred.quad[:, b]), v[:, 0], rtol=1e-9, atol=1e-9
        )
        torch.testing.assert_close(e_tracked[b], emb([dense[b]])[0], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("shared", [False, True])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_fused_kernel_equals_torch_ops_step_by_step(shared, dtype):
    # every output of a tracked step, the embedding included, from both kernels on the same
    # inputs, over more steps than the history's first rows; the workspace is reused between
    # two rollouts as the engine does
    dyn, _rew = _fitted_models(shared=shared)
    emb = BeliefEmbedding([dyn], 3, torch.Generator().manual_seed(2))
    B, T = 5, 12
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == f64 else {"rtol": 1e-4, "atol": 1e-5}
    workspace: dict = {}
    for rollout in range(2):
        tps = {
            k: TrackedPosterior(dyn, B, capacity=T, dtype=dtype, kernel=k,
                                workspace=workspace if k == "fused" else None)
            for k in ("fused", "torch")
        }  # fmt: skip
        for tp in tps.values():
            emb([tp])
        g = torch.Generator().manual_seed(rollout)
        for _ in range(T):
            x = torch.randn(B, S + A, generator=g, dtype=f64)
            preds = {k: tp.predict(tp.features(x)) for k, tp in tps.items()}
            pf, pt = preds["fused"], preds["torch"]
            torch.testing.assert_close(pf.mean, pt.mean, **tol)
            torch.testing.assert_close(pf.quad, pt.quad, **tol)
            torch.testing.assert_close(pf.g, pt.g, **tol)
            y = tps["torch"].sample(pt, torch.randn(pt.mean.shape, generator=g, dtype=f64))
            for k, tp in tps.items():
                tp.observe(preds[k], y)
            torch.testing.assert_close(emb([tps["fused"]]), emb([tps["torch"]]), **tol)
        assert tps["fused"].max_prior_quad.item() == pytest.approx(
            tps["torch"].max_prior_quad.item(), rel=1e-6
        )


def test_fused_kernel_skips_the_history_of_inactive_particles_only():
    # particles that are not active (ended imagined episodes) get the prediction of an empty
    # history; the active ones get the torch ops' prediction; only the active ones decide
    # max_prior_quad (float32_trusted)
    dyn, _rew = _fitted_models()
    emb = BeliefEmbedding([dyn], 3, torch.Generator().manual_seed(2))
    B, T = 6, 5
    tps = {
        k: TrackedPosterior(dyn, B, capacity=T, dtype=torch.float32, kernel=k)
        for k in ("fused", "torch")
    }
    fresh = TrackedPosterior(dyn, B, capacity=T, kernel="torch")  # no history: the fitted one
    for tp in tps.values():
        emb([tp])
    g = torch.Generator().manual_seed(4)
    active = torch.tensor([True, False, True, True, False, True])
    for t in range(T):
        x = torch.randn(B, S + A, generator=g, dtype=f64)
        live = None if t < 2 else active
        if live is not None:  # far off the data: a large |psi|^2 that only inactive ones see
            x[~active] *= 30.0
            far = tps["torch"].features(x).psi[:, ~active].square().sum(-1).max().item()
        preds = {k: tp.predict(tp.features(x), live) for k, tp in tps.items()}
        pf, pt = preds["fused"], preds["torch"]
        on = slice(None) if live is None else active
        for a, b in zip(pf[:3], pt[:3]):
            torch.testing.assert_close(a[:, on], b[:, on], rtol=1e-4, atol=1e-5)
        if live is not None:
            p0 = fresh.predict(fresh.features(x))
            for a, b in zip(pf[:3], p0[:3]):
                torch.testing.assert_close(a[:, ~active], b[:, ~active].to(a), rtol=1e-6, atol=1e-6)
        y = tps["torch"].sample(pt, torch.randn(pt.mean.shape, generator=g, dtype=f64))
        for k, tp in tps.items():
            tp.observe(preds[k], y)
    assert tps["fused"].max_prior_quad.item() == pytest.approx(
        tps["torch"].max_prior_quad.item(), rel=1e-6
    )
    assert tps["fused"].max_prior_quad.item() < far
    for tp in tps.values():  # a wrong shape or a mask that is not bool, on both paths
        for bad in (active[:3], active.double()):
            with pytest.raises(ValueError, match="active must be"):
                tp.predict(tp.features(x), bad)


@pytest.mark.parametrize("belief_input", [True, False])
@pytest.mark.parametrize("kernel", ["fused", "torch"])
def test_skipping_ended_particles_equals_computing_every_one(belief_input, kernel, monkeypatch):
    # skip_ended (the default): no history products for ended particles, and no steps once
    # all have ended; every return, end state and alive flag is, bit for bit, that of the
    # engine that computes every particle to the horizon
    dyn, rew = _fitted_models()
    policy = _policy(3 if belief_input else 0)
    emb = BeliefEmbedding([dyn, rew], 3, torch.Generator().manual_seed(5)) if belief_input else None
    g = torch.Generator().manual_seed(9)
    th = torch.randn(3, policy.num_params, generator=g, dtype=f64)
    s0 = torch.rand(6, S, generator=g, dtype=f64) * 2 - 1
    calls = []  # (t, running particles) of each fused kernel call
    step = kernels.history_step

    def counting(*args):
        active = args[-1]
        calls.append((args[3], int(active.sum()) if len(active) else args[-2]))
        return step(*args)

    monkeypatch.setattr(kernels, "history_step", counting)

    for done in (lambda s, a, s_next: s_next[..., 0] > 0.3, lambda s, a, s_next: s[..., 0] < 9):
        res = {}
        for skip in (False, True):
            calls.clear()
            eng = RolloutEngine(
                dyn, policy, horizon=10, gamma=0.9, reward_model=rew, embedding=emb,
                terminal_fn=done, kernel=kernel, skip_ended=skip,
            )  # fmt: skip
            nz = eng.draw_noise(6, torch.Generator().manual_seed(3))
            plain = eng.evaluate(th, s0, nz)
            steps = {t for t, _ in calls}  # the steps the kernel ran
            res[skip] = plain, eng.evaluate(th, s0, nz, record=True)  # record: every step
        (every, every_rec), (skipped, skipped_rec) = res[False], res[True]
        assert not every.alive.all()
        for a, b in ((skipped, every), (skipped_rec, every)):  # bit for bit
            assert torch.equal(a.particle_returns, b.particle_returns)
            assert torch.equal(a.end_states, b.end_states) and torch.equal(a.alive, b.alive)
        for name in ("states", "rewards"):
            assert torch.equal(getattr(skipped_rec, name), getattr(every_rec, name))
        if kernel == "fused":
            assert min(on for _, on in calls) < 18  # some ended particles were skipped
        if not every.alive.any() and kernel == "fused":  # all end at their first step
            assert steps == {0}  # so the rollout stops after it


def test_fused_kernel_two_predictions_before_an_update_keep_their_own_rows():
    # the fused kernel writes g straight into the next history row; a second prediction
    # before observe must not overwrite the first one's row
    dyn, _rew = _fitted_models()
    B = 4
    tps = {k: TrackedPosterior(dyn, B, capacity=3, kernel=k) for k in ("fused", "torch")}
    g = torch.Generator().manual_seed(3)
    x1, x2, xq = (torch.randn(B, S + A, generator=g, dtype=f64) for _ in range(3))
    y = torch.randn(dyn.num_groups, B, dyn.targets_per_group, generator=g, dtype=f64)
    out = {}
    for k, tp in tps.items():
        tp.observe(tp.predict(tp.features(x2)), y)  # one ordinary step first
        first = tp.predict(tp.features(x1))
        tp.predict(tp.features(x2))  # not observed
        tp.observe(first, y)
        out[k] = tp.predict(tp.features(xq))
    for a, b in zip(out["fused"][:3], out["torch"][:3]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_fused_kernel_names_wrong_shapes_before_the_kernel_sees_them():
    dyn, _rew = _fitted_models()
    tp = TrackedPosterior(dyn, 4, capacity=2, kernel="fused")
    feats = tp.features(torch.zeros(4, S + A, dtype=f64))
    with pytest.raises(ValueError, match="features must be psi"):
        tp.predict(feats._replace(psi=feats.psi[:, :3]))
    pred = tp.predict(feats)
    with pytest.raises(ValueError, match="y must be"):
        tp.observe(pred, torch.zeros(dyn.num_groups, 3, 1, dtype=f64))


def test_auto_kernel_is_fused_on_one_cpu_thread_only():
    from bayes_policy_search.belief import resolve_kernel

    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert resolve_kernel("auto", "cpu") == "fused"
        assert resolve_kernel("auto", "cuda") == "torch"
        torch.set_num_threads(2)
        assert resolve_kernel("auto", "cpu") == "torch"
        assert resolve_kernel("fused", "cpu") == "fused"  # asked for: whatever the threads
    finally:
        torch.set_num_threads(threads)


def test_float64_engine_finite_on_ill_conditioned_posterior():
    # deterministic data and a tiny noise floor: the fitted precision is badly conditioned
    g = torch.Generator().manual_seed(0)
    dyn, rew = _ill_conditioned_models()
    policy = _policy(0)
    eng = RolloutEngine(dyn, policy, horizon=30, gamma=0.99, reward_model=rew)
    th = torch.randn(8, policy.num_params, generator=g, dtype=f64)
    res = eng.evaluate(th, torch.rand(10, S, generator=g, dtype=f64) * 4 - 2, eng.draw_noise(10, g))
    assert torch.isfinite(res.returns).all()


def _ill_conditioned_models():
    # deterministic data, tiny noise: fitted variances far from the data are ~1e6 x the noise
    g = torch.Generator().manual_seed(0)
    x = torch.rand(200, S + A, generator=g, dtype=f64) * 2 - 1
    dyn = BLRRegressor(S + A, S, 30, delta=True, noise_std_floor=1e-4, noise_std=1e-3)
    dyn.fit(x, x[:, :S] + 0.05 * torch.sin(3 * x[:, 1:3]), iterations=30)
    rew = BLRRegressor(S + A, 1, 20, noise_std_floor=1e-4, noise_std=1e-3)
    rew.fit(x, -(x[:, :1] ** 2), iterations=30)
    return dyn, rew


@pytest.mark.parametrize("kernel", ["fused", "torch"])
@pytest.mark.parametrize("ill_conditioned", [False, True])
def test_float32_history_matches_float64_engine(ill_conditioned, kernel):
    # float32 only stores the whitened histories; features, means and states stay float64
    g = torch.Generator().manual_seed(0)
    dyn, rew = _ill_conditioned_models() if ill_conditioned else _fitted_models()
    policy = _policy(3)
    emb = BeliefEmbedding([dyn, rew], 3, torch.Generator().manual_seed(0))
    th = torch.randn(6, policy.num_params, generator=g, dtype=f64)
    s0 = torch.rand(7, S, generator=g, dtype=f64) * 2 - 1
    out = {}
    for dtype in (torch.float32, f64):
        eng = RolloutEngine(
            dyn, policy, horizon=25, gamma=0.99, reward_model=rew, embedding=emb, dtype=dtype,
            kernel=kernel,
        )  # fmt: skip
        out[dtype] = eng.evaluate(th, s0, eng.draw_noise(7, torch.Generator().manual_seed(1)))
    assert torch.isfinite(out[torch.float32].particle_returns).all()
    ref = out[f64]
    if ill_conditioned:
        # fitted variances reach far above FLOAT32_MAX_PRIOR_QUAD noise variances here, so the
        # engine must not trust float32: the generation is float64, bit for bit
        assert out[torch.float32].float64_rerun
        torch.testing.assert_close(out[torch.float32].returns, ref.returns, rtol=0, atol=0)
        return
    assert not out[torch.float32].float64_rerun  # trusted: it really ran in float32
    assert not torch.equal(out[torch.float32].returns, ref.returns)
    # far below the Monte Carlo error of the fitness itself (its standard error over particles)
    std_err = ref.particle_returns.std(-1) / ref.particle_returns.shape[-1] ** 0.5
    diff = (out[torch.float32].returns - ref.returns).abs()
    assert (diff <= 0.01 * std_err).all(), (diff / std_err).max()


def test_float32_history_falls_back_to_float64_far_from_the_data():
    # start states far outside the data, where a float32 Sherman-Morrison history is not
    # trusted (FLOAT32_MAX_PRIOR_QUAD): the generation is computed again in float64
    dyn, rew = _ill_conditioned_models()
    policy = _policy(0)
    g = torch.Generator().manual_seed(0)
    th = torch.randn(3, policy.num_params, generator=g, dtype=f64)
    s0 = 5.0 + torch.rand(4, S, generator=g, dtype=f64)
    res, f32 = {}, torch.float32
    for dtype in (f32, f64):
        eng = RolloutEngine(dyn, policy, horizon=6, gamma=0.99, reward_model=rew, dtype=dtype)
        res[dtype] = eng.evaluate(th, s0, eng.draw_noise(4, torch.Generator().manual_seed(1)))
        if dtype == torch.float32:
            eng32 = eng
        tp = TrackedPosterior(dyn, 4, capacity=1, dtype=dtype)
        tp.predict(tp.features(torch.cat([s0, torch.zeros(4, A, dtype=f64)], -1)))
        assert tp.float32_trusted == (dtype == f64)
    assert res[torch.float32].float64_rerun and not res[f64].float64_rerun
    torch.testing.assert_close(res[torch.float32].returns, res[f64].returns, rtol=0, atol=0)
    # from then on this engine computes in float64 straight away, even near the data, where
    # a fresh float32 engine is trusted
    fresh = RolloutEngine(dyn, policy, horizon=6, gamma=0.99, reward_model=rew, dtype=f32)
    zero = torch.zeros_like(th)  # a = 0 at every step: the particles stay in the data
    for eng, rerun in ((eng32, True), (fresh, False)):
        near = eng.evaluate(zero, s0 - 5.5, eng.draw_noise(4, torch.Generator().manual_seed(2)))
        assert near.float64_rerun == rerun


def _frozen_after_end(free_states, alive):
    """The states ``(C, P, H + 1, S)`` of particles that stay where they ended: a slow loop
    over steps, ``alive (C, P, H)`` 1 where the particle was running at the start of step t;
    while running they are the free trajectories (particles do not interact)."""
    want = free_states.clone()
    for t in range(alive.shape[-1]):
        stopped = alive[..., t] == 0
        want[:, :, t + 1][stopped] = want[:, :, t][stopped]
    return want


def test_terminal_fn_ends_the_reward_of_a_particle_after_its_terminating_step():
    dyn, rew = _fitted_models()
    policy = _policy(0)
    g = torch.Generator().manual_seed(5)
    th = torch.randn(2, policy.num_params, generator=g, dtype=f64)
    s0 = torch.rand(6, S, generator=g, dtype=f64) * 2 - 1

    def done(s, a, s_next):  # "the episode ends once the first state coordinate passes 0"
        return s_next[..., 0] > 0.0

    res = {}
    for fn in (None, done):
        eng = RolloutEngine(dyn, policy, horizon=8, gamma=0.9, reward_model=rew, terminal_fn=fn)
        noise = eng.draw_noise(6, torch.Generator().manual_seed(6))
        res[fn] = eng.evaluate(th, s0, noise, record=True)
    free, ended = res[None], res[done]
    term = done(None, None, free.states[:, :, 1:])  # (C, P, H): did step t end the episode?
    alive = torch.cumprod(torch.cat([torch.ones_like(term[..., :1]), ~term[..., :-1]], -1), -1)
    assert term.any() and not alive.all()
    torch.testing.assert_close(ended.states, _frozen_after_end(free.states, alive))
    torch.testing.assert_close(ended.rewards, free.rewards * alive)
    assert free.alive.all() and torch.equal(ended.alive, ~term.any(-1))  # after the H steps
    for res in (free, ended):  # every evaluation returns where its particles ended
        assert torch.equal(res.end_states, res.states[:, :, -1])
    disc = 0.9 ** torch.arange(8, dtype=f64)
    torch.testing.assert_close(ended.particle_returns, (ended.rewards * disc).sum(-1))


def test_boundary_fn_ends_a_particle_after_the_step_that_reaches_it_without_a_bonus():
    # a wall (Task.boundary_fn): the particle earns the reward of the step that reaches it,
    # nothing after; a terminal bonus is paid only where terminal_fn ends the particle
    dyn, rew = _fitted_models()
    policy = _policy(0)
    g = torch.Generator().manual_seed(7)
    th = torch.randn(2, policy.num_params, generator=g, dtype=f64)
    s0 = torch.rand(6, S, generator=g, dtype=f64) * 2 - 1

    def wall(s, a, s_next):
        return s_next[..., 1].abs() >= 0.5

    def never(s, a, s_next):
        return torch.zeros(s_next.shape[:-1], dtype=torch.bool)

    kw = {"horizon": 8, "gamma": 0.9, "reward_model": rew}
    free = RolloutEngine(dyn, policy, **kw)
    walled = RolloutEngine(
        dyn, policy, **kw, terminal_fn=never, boundary_fn=wall, terminal_bonus=(50.0, 1.0)
    )
    res = {}
    for name, eng in (("free", free), ("walled", walled)):
        noise = eng.draw_noise(6, torch.Generator().manual_seed(8))
        res[name] = eng.evaluate(th, s0, noise, record=True)
    free_r, walled_r = res["free"], res["walled"]
    hit = wall(None, None, free_r.states[:, :, 1:])  # (C, P, H)
    alive = torch.cumprod(torch.cat([torch.ones_like(hit[..., :1]), ~hit[..., :-1]], -1), -1)
    assert hit.any() and not alive.all() and alive[..., 0].all()
    torch.testing.assert_close(walled_r.states, _frozen_after_end(free_r.states, alive))
    torch.testing.assert_close(walled_r.rewards, free_r.rewards * alive)  # and no bonus
    assert torch.equal(walled_r.alive, ~hit.any(-1))
