"""Measures where a run's dynamics model is wrong for its policy: one-step and k-step errors on real episodes (shown in docs/experiments.md).

Where a run's dynamics model is wrong for the policy it trained: one-step and k-step errors on real episodes.

For a finished ``wme train`` run directory (its ``policy/`` and ``iterK/stage/model``) and its dataset:

1. one-step errors of the elite-mean prediction, |E[s'] - s'| per state dimension and r_hat - r, and the
   elites' disagreement (``wme.models.elite_disagreement``), on the first ``--rows`` offline rows and on
   ``--steps`` real transitions of the run's deterministic policy (gymnasium, seed ``--seed``); and whether
   the model's predicted next states trigger the task's termination rule where the real ones did;
2. k-step drift: from every 7th real state of those episodes, the elite-mean model rolled k steps with the
   same policy (no noise), against the real state k steps later in the same episode: mean |error| of the
   torso height (dim 0), angle (dim 1) and forward velocity (dim 8), and the mean height / velocity of both.

The reading it was written for (2026-12-21, walker2d-medium, benchmarks/RESULTS.md): one-step errors on the
policy's real states as small as on the data and every real fall predicted, yet k-step rollouts drift to a
higher torso and keep walking where the real walker sinks and falls: the error the policy exploits is a
compounding bias, which no one-step quantity (c_hat, disagreement) can see.

    WME_DATA_DIR=/work/cache/d4rl-200k .venv/bin/python benchmarks/d4rl/model_drift.py RUN_DIR [--iteration 1]
"""

from __future__ import annotations

import argparse
import json
import os

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme.agents.sac.agent import load_policy
from wme.data import load
from wme.data.collect import collect
from wme.envs.termination import get_termination_fn

ENV_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}


def elite_mean_step(model, obs, actions):
    """(next state (B, S), reward (B,)) of the elites' mean prediction (targets: r, then s' - s)."""
    mean, _ = wmodels.predict(model, obs, actions)
    mu = mean[jnp.asarray(model.elites)].mean(0)
    return obs + mu[:, 1:], mu[:, 0]


def one_step(model, data, termination_fn, rows=None) -> dict:
    n = data.size if rows is None else min(rows, data.size)
    o, a = jnp.asarray(data.observations[:n]), jnp.asarray(data.actions[:n])
    nxt, r = elite_mean_step(model, o, a)
    err = np.abs(np.asarray(nxt) - data.next_observations[:n])
    t_pred = np.asarray(termination_fn(o, a, nxt), bool)
    t_real = np.asarray(data.terminals[:n], bool)
    dis = wmodels.dataset_disagreement(model, data.observations[:n], data.actions[:n])
    return {"rows": int(n), "next_state_abs_error": [round(float(x), 4) for x in err.mean(0)],
            "reward_error_mean": float(np.mean(np.asarray(r) - data.rewards[:n])),
            "reward_mean": float(np.mean(data.rewards[:n])),
            "disagreement_median": float(np.median(dis)), "disagreement_q99": float(np.quantile(dis, 0.99)),
            "real_terminals": int(t_real.sum()), "predicted_terminals": int(t_pred.sum()),
            "both": int(np.sum(t_real & t_pred))}


def drift(model, policy, real, ks=(1, 10, 30, 100, 200)) -> list[dict]:
    ends = (real.terminals | real.timeouts).astype(int)
    episode = np.cumsum(np.concatenate([[0], ends[:-1]]))
    out = []
    for k in ks:
        idx = np.array([i for i in range(0, real.size - k, 7) if episode[i + k] == episode[i]], int)
        if idx.size < 5:
            continue
        o = jnp.asarray(real.observations[idx])
        for _ in range(k):
            o, _ = elite_mean_step(model, o, policy(o))
        pred, true = np.asarray(o), real.observations[idx + k]
        err = np.abs(pred - true)
        out.append({"k": k, "starts": int(idx.size), "height_abs_error": float(err[:, 0].mean()),
                    "angle_abs_error": float(err[:, 1].mean()), "xvel_abs_error": float(err[:, 8].mean()),
                    "real_height": float(true[:, 0].mean()), "model_height": float(pred[:, 0].mean()),
                    "real_xvel": float(true[:, 8].mean()), "model_xvel": float(pred[:, 8].mean())})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir")
    p.add_argument("--iteration", type=int, default=None, help="model stage (default: the last)")
    p.add_argument("--rows", type=int, default=20_000, help="offline rows for the one-step errors")
    p.add_argument("--steps", type=int, default=3_000, help="real transitions of the policy")
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    with open(os.path.join(args.run_dir, "config.json")) as f:
        header = json.load(f)
    task = header["task"]
    it = args.iteration if args.iteration is not None else int(header["config"]["num_iterations"]) - 1
    model = wmodels.load_model(os.path.join(args.run_dir, f"iter{it}", "stage", "model"))
    pol, _, _, _ = load_policy(os.path.join(args.run_dir, "policy"), deterministic=True)
    key = jax.random.PRNGKey(0)
    policy = lambda o: pol(o, key)  # noqa: E731  (deterministic: the key is unused)
    real = collect(gym.make(ENV_IDS[task]), lambda o, rng: np.asarray(policy(jnp.asarray(o[None], jnp.float32)))[0],
                   args.steps, seed=args.seed)
    term = get_termination_fn(task)
    ends = np.where(real.terminals | real.timeouts)[0]
    res = {"run_dir": args.run_dir, "iteration": it, "dataset": header["dataset"],
           "data": one_step(model, load(header["dataset"]), term, args.rows),
           "policy": one_step(model, real, term), "policy_episode_lengths": np.diff(np.concatenate([[-1], ends])).tolist(),
           "drift": drift(model, policy, real)}
    for name in ("data", "policy"):
        r = res[name]
        print(f"{name:>6}: {r['rows']} rows; |E s' - s'| per dim {r['next_state_abs_error']}")
        print(f"        r_hat - r {r['reward_error_mean']:+.4f} (r mean {r['reward_mean']:.3f}); disagreement median "
              f"{r['disagreement_median']:.3f}, q99 {r['disagreement_q99']:.3f}; terminals real {r['real_terminals']}, "
              f"predicted {r['predicted_terminals']}, both {r['both']}")
    print("policy episode lengths:", res["policy_episode_lengths"])
    for d in res["drift"]:
        print(f"k={d['k']:3d} ({d['starts']} starts): |error| height {d['height_abs_error']:.3f}, angle "
              f"{d['angle_abs_error']:.3f}, x-velocity {d['xvel_abs_error']:.3f}; height real {d['real_height']:.3f} / "
              f"model {d['model_height']:.3f}; x-velocity real {d['real_xvel']:.3f} / model {d['model_xvel']:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
