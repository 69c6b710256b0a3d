"""Measures unifloral's MOPO pieces on wme's rows, for the speed comparison (results in benchmarks/peers/README.md; their place on the site: docs/performance.md).

unifloral's MOPO pieces timed on wme's rows (run in unifloral's own environment, see README.md here).

Nothing of unifloral is changed or copied: its single-file scripts ``algorithms/dynamics.py``, ``mopo.py`` and
``sac_n.py`` are imported as modules and their functions called as their ``__main__`` blocks call them, with
their defaults (7 x 4 x 200 ensemble, batch 256; MOPO rollouts of 50,000 x 5 every 1,000 updates, 5 % real
rows; their 3 x 256 actor and critics) and ``num_critics=2`` (MOPO's SAC has two critics; their default 10 is
SAC-N's). The patches: the rows come from an ``.npz`` (D4RL, gym and wandb, imported only to load data, make
environments and log, are stand-in modules), ``jax.tree_map`` (removed from JAX after the versions they pin)
is pointed at ``jax.tree_util.tree_map``, and timers wrap the calls:

  ensemble    ``train_dynamics_model`` with ``num_epochs`` k+1 and 1, each timed on its second call (JAX's
              persistent compilation cache holds the first call's program): rows/s = training rows x k / difference
  sac         ``sac_n.make_train_step`` scanned over ``--sac-steps`` steps (jitted; compile excluded), updates/s
  mstep       ``mopo.make_train_step`` (its rollout inside the step every 1,000 updates) scanned over
              ``--mstep-steps`` steps as its main loop does (jitted; compile excluded), updates/s
  rollout     the ensemble's ``make_rollout_fn`` of 50,000 start states x 5 steps (jitted), seconds

    /work/peers/unifloral-venv/bin/python benchmarks/peers/unifloral_speed.py --repo /work/peers/unifloral \
        --data rows.npz --json out.json
"""

import argparse
import dataclasses
import json
import os
import sys
import time
import types

import numpy as np


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repo", required=True, help="unifloral checkout (commit f2dc127)")
    p.add_argument("--data", required=True)
    p.add_argument("--parts", nargs="+", default=["ensemble", "sac", "mstep", "rollout"])
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--sac-steps", type=int, default=300)
    p.add_argument("--mstep-steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args()

    for name in ("d4rl", "gym", "wandb"):  # data loading / environments / logging only
        sys.modules.setdefault(name, types.ModuleType(name))
    import jax
    import jax.numpy as jnp

    if not hasattr(jax, "tree_map"):
        jax.tree_map = jax.tree_util.tree_map
    sys.path.insert(0, os.path.join(args.repo, "algorithms"))
    import dynamics as U
    import mopo as M
    import sac_n as SN

    d = np.load(args.data)
    ds = U.Transition(obs=jnp.array(d["observations"]), action=jnp.array(d["actions"]),
                      reward=jnp.array(d["rewards"]), next_obs=jnp.array(d["next_observations"]),
                      next_action=jnp.roll(d["actions"], -1, axis=0), done=jnp.array(d["terminals"]))
    n, obs_dim = ds.obs.shape
    act_dim = ds.action.shape[1]
    out = {"peer": "unifloral", "commit": "f2dc127", "jax": jax.__version__, "rows": int(n), "loadavg": {}}
    rng = jax.random.PRNGKey(args.seed)

    # ---- dynamics.py's __main__
    dargs = U.Args(dataset="hopper-medium-v2", seed=args.seed)
    net = U.EnsembleDynamicsModel(obs_dim=obs_dim, action_dim=act_dim, num_ensemble=dargs.num_ensemble,
                                  n_layers=dargs.n_layers, layer_size=dargs.layer_size)
    ts0 = U.create_train_state(dargs, jax.random.PRNGKey(1), net, [jnp.zeros(obs_dim + act_dim)])

    def train(k):
        a = dataclasses.replace(dargs, num_epochs=k)
        ts, elites = U.train_dynamics_model(ts0, a, ds, jax.random.PRNGKey(2))
        jax.block_until_ready(ts.params)
        return ts, elites

    if "ensemble" in args.parts:
        # train_dynamics_model compiles on every call (its epoch function is a new closure each time); with JAX's
        # persistent compilation cache the second call of each length finds the program compiled, so the timed
        # calls are execution only
        import tempfile

        jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="unifloral_jax_cache_"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        times = {}
        for k in (1, 1 + args.epochs):
            train(k)  # compiles into the cache
            out["loadavg"][f"ensemble_{k}"] = os.getloadavg()[0]
            t0 = time.perf_counter()
            ts, elites = train(k)
            times[k] = time.perf_counter() - t0
        train_rows = (int((1 - dargs.validation_split) * n) // dargs.batch_size) * dargs.batch_size
        secs = times[1 + args.epochs] - times[1]
        out["ensemble"] = {"train_rows": train_rows, "epochs": args.epochs, "seconds": secs,
                           "rows_per_second": train_rows * args.epochs / secs, "seconds_1_epoch_call": times[1]}
        print("ensemble", out["ensemble"], flush=True)
    else:
        ts, elites = train(1)

    # ---- mopo.py's __main__ (num_critics 2)
    margs = M.Args(dataset="hopper-medium-v2", num_critics=2, seed=args.seed)
    actor_net, q_net, alpha_net = M.TanhGaussianActor(act_dim), M.VectorQ(margs.num_critics), M.EntropyCoef()

    def agent(mod, a):
        r = jax.random.split(jax.random.PRNGKey(3), 3)
        dummy_obs, dummy_act = jnp.zeros(obs_dim), jnp.zeros(act_dim)
        return mod.AgentTrainState(actor=mod.create_train_state(a, r[0], actor_net, [dummy_obs]),
                                   vec_q=mod.create_train_state(a, r[1], q_net, [dummy_obs, dummy_act]),
                                   vec_q_target=mod.create_train_state(a, r[1], q_net, [dummy_obs, dummy_act]),
                                   alpha=mod.create_train_state(a, r[2], alpha_net, []))

    dyn = U.EnsembleDynamics(net, ts.params, elites, U.get_termination_fn("hopper-medium-v2"), None, None)
    dyn.dataset = ds
    size = margs.rollout_batch_size * margs.rollout_length * margs.model_retain_epochs
    buf = jax.tree_map(lambda x: jnp.zeros((size, *x.shape[1:])), ds)
    rollout_fn = dyn.make_rollout_fn(batch_size=margs.rollout_batch_size, rollout_length=margs.rollout_length,
                                     step_penalty_coef=margs.step_penalty_coef)

    if "rollout" in args.parts:
        params = agent(M, margs).actor.params
        policy_fn = lambda obs, r: actor_net.apply(params, obs).sample(seed=r)  # noqa: E731
        roll = jax.jit(lambda r, b: rollout_fn(r, policy_fn, b))
        jax.block_until_ready(roll(rng, buf))
        secs = []
        for r in range(3):
            out["loadavg"][f"rollout_{r}"] = os.getloadavg()[0]
            t0 = time.perf_counter()
            jax.block_until_ready(roll(jax.random.PRNGKey(10 + r), buf))
            secs.append(time.perf_counter() - t0)
        out["rollout"] = {"start_states": 50000, "length": 5, "seconds": secs, "seconds_median": float(np.median(secs))}
        print("rollout", out["rollout"], flush=True)

    def timed_scan(step, state, steps, key):
        run = jax.jit(lambda s: jax.lax.scan(step, s, None, steps)).lower(state).compile()
        out["loadavg"][key] = os.getloadavg()[0]
        t0 = time.perf_counter()
        jax.block_until_ready(run(state))
        secs = time.perf_counter() - t0
        return {"steps": steps, "seconds": secs, "updates_per_second": steps / secs}

    if "sac" in args.parts:
        sargs = SN.Args(dataset="hopper-medium-v2", num_critics=2, seed=args.seed)
        step = SN.make_train_step(sargs, actor_net.apply, q_net.apply, alpha_net.apply, ds)
        out["sac"] = timed_scan(step, (rng, agent(SN, sargs)), args.sac_steps, "sac")
        print("sac", out["sac"], flush=True)

    if "mstep" in args.parts:
        step = M.make_train_step(margs, actor_net.apply, q_net.apply, alpha_net.apply, ds, rollout_fn)
        out["mstep"] = timed_scan(step, (rng, agent(M, margs), buf), args.mstep_steps, "mstep")
        out["mstep"]["rollouts"] = (args.mstep_steps + margs.rollout_interval - 1) // margs.rollout_interval
        print("mstep", out["mstep"], flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
