"""Pendulum-v1 seed 1, known reward, belief off, after the random episode: where is the
fitted dynamics model wrong along the true trajectories of the policy CMA-ES finds on it?
(Numbers quoted in README, Results, and pendulum_model_vs_true.txt.)

    OMP_NUM_THREADS=1 PYTHONPATH=. .venv/bin/python results/oneoff/pendulum_seed1_model_error.py 1
"""
import sys, numpy as np, torch
sys.path.insert(0, "results/oneoff")
from agents import BayesPolicySearchAgent
from bayes_policy_search.config import thesis_config
from bayes_policy_search.envs.rewards import pendulum_start_states
from bayes_policy_search.optim.cmaes import CMAESTrainer
from pendulum_true_model_horizon import rollout, step
torch.set_num_threads(1)
seed=int(sys.argv[1])
cfg = thesis_config("Pendulum-v1", reward="known", belief_tracking=False, belief_input=False)
agent = BayesPolicySearchAgent("Pendulum-v1", cfg, seed=seed)
agent.learn(1); agent.fit_models(); engine = agent.rollout_engine()
obs = np.concatenate(agent.data["obs"]); print("data |thdot| max %.2f, 95%% %.2f"%(np.abs(obs[:,2]).max(), np.percentile(np.abs(obs[:,2]),95)), "cos>0.9 frac %.3f"%(obs[:,0]>0.9).mean())
x0 = agent.policy.get_flat().numpy()
def model_fitness(thetas):
    s0 = agent.sample_start_states(cfg.particles)
    noise = engine.draw_noise(cfg.particles, agent.rollout_generator)
    return engine.evaluate(thetas, s0, noise).returns.to(torch.float64)
th = CMAESTrainer(cfg.cmaes, seed).optimize(model_fitness, x0).theta
theta = torch.from_numpy(th)[None]
ge = torch.Generator().manual_seed(999)
s = pendulum_start_states(1000, ge)[None]
S, A, N = [], [], []
for t in range(35):
    a = agent.policy.population_forward(theta, s); s2 = step(s, a)
    S.append(s[0]); A.append(a[0]); N.append(s2[0]); s = s2
S, A, N = torch.cat(S), torch.cat(A), torch.cat(N)
print("share of steps at |thdot| > 6: %.2f" % (S[:, 2].abs() > 6).double().mean())
mean, var = agent.dynamics.predict(torch.cat([S, A], -1))
err = (mean - N)
z = err / var.sqrt()
v = S[:, 2].abs(); c = S[:, 0]
print("region | n | rmse thdot | mean |z| thdot | pred sd thdot")
for name, m in [("|v|<2", v < 2), ("2<|v|<4", (v >= 2) & (v < 4)), ("4<|v|<6", (v >= 4) & (v < 6)), ("|v|>6", v >= 6), ("cos>0.9", c > 0.9), ("cos>0.9,|v|<2", (c>0.9)&(v<2))]:
    if m.sum() == 0: continue
    print(name, int(m.sum()), "%.3f" % err[m, 2].pow(2).mean().sqrt(), "%.2f" % z[m, 2].abs().mean(), "%.3f" % var[m, 2].sqrt().mean())
mc = torch.maximum(torch.minimum(mean, agent.state_high), agent.state_low)
err = mc - N; z = err / var.sqrt()
print("after clipping to the state box")
for name, m in [("|v|<6", v < 6), ("|v|>6", v >= 6), ("|v|>7.5", v >= 7.5)]:
    print(name, int(m.sum()), "rmse cos,sin,thdot", [round(float(err[m, i].pow(2).mean().sqrt()),3) for i in range(3)], "|z|", [round(float(z[m, i].abs().mean()),2) for i in range(3)], "sd", [round(float(var[m, i].sqrt().mean()),3) for i in range(3)])
