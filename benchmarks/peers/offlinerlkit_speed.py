"""Measures OfflineRL-Kit's MOPO pieces on wme's rows, for the speed comparison (results in benchmarks/peers/README.md; their place on the site: docs/performance.md).

OfflineRL-Kit's MOPO pieces timed on wme's rows (run in OfflineRL-Kit's own environment, see README.md here).

Nothing of OfflineRL-Kit is changed or copied: this script builds its objects exactly as its
``run_example/run_mopo.py`` does (7 x 4 x 200 ensemble, SAC 2 x 256, batch 256, rollouts of 50,000 x 5 every
1,000 updates, real ratio 0.05), but loads the rows from an ``.npz`` instead of D4RL (the data-loading patch)
and wraps timers around its calls (the timer patch):

  ensemble    ``EnsembleDynamics.train(data, logger, max_epochs=k)``: rows/s = training rows x epochs / s,
              as (time of k+1 epochs - time of 1 epoch) so the set-up is not counted
  sac         ``SACPolicy.learn`` (what ``MOPOPolicy.learn`` calls) on ``ReplayBuffer.sample(256)`` batches
              (sampling included), updates/s
  mstep       ``MBPolicyTrainer.train``'s step loop (rollouts every 1,000 steps, MOPO's penalised rewards,
              5 % real rows): the steps are timed through its tqdm bar; the per-epoch evaluation in the
              environment is cut off (a stand-in env ends the run when it is reset), updates/s
  rollout     ``MOPOPolicy.rollout`` of 50,000 start states x 5 steps, seconds

    /work/peers/orlkit-venv/bin/python benchmarks/peers/offlinerlkit_speed.py --data rows.npz --json out.json
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np
import torch


def load_rows(path):
    d = np.load(path)
    return {k: d[k] for k in ("observations", "actions", "next_observations", "rewards", "terminals")}


class _StopRun(Exception):
    pass


class _EndEnv:
    """Stand-in evaluation env: MBPolicyTrainer evaluates after each epoch's steps; this ends the run there."""

    def reset(self):
        raise _StopRun


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True)
    p.add_argument("--parts", nargs="+", default=["ensemble", "sac", "mstep", "rollout"])
    p.add_argument("--epochs", type=int, default=2, help="timed ensemble epochs (plus one untimed)")
    p.add_argument("--sac-steps", type=int, default=300)
    p.add_argument("--mstep-steps", type=int, default=2000, help="M-step steps (a rollout every 1,000)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    from offlinerlkit.buffer import ReplayBuffer
    from offlinerlkit.dynamics import EnsembleDynamics
    from offlinerlkit.modules import ActorProb, Critic, EnsembleDynamicsModel, TanhDiagGaussian
    from offlinerlkit.nets import MLP
    from offlinerlkit.policy import MOPOPolicy
    from offlinerlkit.policy_trainer import MBPolicyTrainer
    from offlinerlkit.policy_trainer import mb_policy_trainer
    from offlinerlkit.utils.logger import Logger
    from offlinerlkit.utils.scaler import StandardScaler
    from offlinerlkit.utils.termination_fns import get_termination_fn

    data = load_rows(args.data)
    n, obs_dim = data["observations"].shape
    act_dim = data["actions"].shape[1]
    dev = "cpu"
    out = {"peer": "OfflineRL-Kit", "commit": "e3ce697", "torch": torch.__version__, "threads": args.threads,
           "rows": int(n), "loadavg": {}}
    # ---- run_mopo.py's objects (its defaults; hopper's rollout length 5, penalty 5.0)
    actor_backbone = MLP(input_dim=obs_dim, hidden_dims=[256, 256])
    c1 = MLP(input_dim=obs_dim + act_dim, hidden_dims=[256, 256])
    c2 = MLP(input_dim=obs_dim + act_dim, hidden_dims=[256, 256])
    dist = TanhDiagGaussian(latent_dim=actor_backbone.output_dim, output_dim=act_dim, unbounded=True,
                            conditioned_sigma=True, max_mu=1.0)
    actor, critic1, critic2 = ActorProb(actor_backbone, dist, dev), Critic(c1, dev), Critic(c2, dev)
    opt = lambda m, lr: torch.optim.Adam(m.parameters(), lr=lr)  # noqa: E731
    log_alpha = torch.zeros(1, requires_grad=True, device=dev)
    alpha = (-act_dim, log_alpha, torch.optim.Adam([log_alpha], lr=1e-4))
    dyn_model = EnsembleDynamicsModel(obs_dim=obs_dim, action_dim=act_dim, hidden_dims=[200, 200, 200, 200],
                                      num_ensemble=7, num_elites=5,
                                      weight_decays=[2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4], device=dev)
    dynamics = EnsembleDynamics(dyn_model, torch.optim.Adam(dyn_model.parameters(), lr=1e-3), StandardScaler(),
                                get_termination_fn(task="hopper"), penalty_coef=5.0)
    policy = MOPOPolicy(dynamics, actor, critic1, critic2, opt(actor, 1e-4), opt(critic1, 3e-4), opt(critic2, 3e-4),
                        tau=0.005, gamma=0.99, alpha=alpha)
    real_buffer = ReplayBuffer(buffer_size=n, obs_shape=(obs_dim,), obs_dtype=np.float32, action_dim=act_dim,
                               action_dtype=np.float32, device=dev)
    real_buffer.load_dataset({**data, "terminals": data["terminals"].astype(np.float32)})
    fake_buffer = ReplayBuffer(buffer_size=5 * 50000 * 5, obs_shape=(obs_dim,), obs_dtype=np.float32,
                               action_dim=act_dim, action_dtype=np.float32, device=dev)
    logdir = tempfile.mkdtemp(prefix="orlkit_")
    logger = Logger(logdir, {"consoleout_backup": "stdout", "policy_training_progress": "csv",
                             "dynamics_training_progress": "csv"})

    if "ensemble" in args.parts:
        holdout = min(int(n * 0.2), 1000)
        times = {}
        for k in (1, 1 + args.epochs):
            out["loadavg"][f"ensemble_{k}"] = os.getloadavg()[0]
            t0 = time.perf_counter()
            dynamics.train(real_buffer.sample_all(), logger, max_epochs=k, max_epochs_since_update=10**6)
            times[k] = time.perf_counter() - t0
        secs = times[1 + args.epochs] - times[1]
        out["ensemble"] = {"train_rows": n - holdout, "epochs": args.epochs, "seconds": secs,
                           "rows_per_second": (n - holdout) * args.epochs / secs, "seconds_1_epoch_call": times[1]}
        print("ensemble", out["ensemble"], flush=True)
    else:  # the later parts need a model that predicts something: one epoch
        dynamics.train(real_buffer.sample_all(), logger, max_epochs=1)

    if "rollout" in args.parts:
        init = real_buffer.sample(50000)["observations"].cpu().numpy()
        policy.rollout(init[:100], 5)
        secs = []
        for r in range(3):
            out["loadavg"][f"rollout_{r}"] = os.getloadavg()[0]
            t0 = time.perf_counter()
            transitions, _ = policy.rollout(init, 5)
            secs.append(time.perf_counter() - t0)
        out["rollout"] = {"start_states": 50000, "length": 5, "seconds": secs, "seconds_median": float(np.median(secs))}
        print("rollout", out["rollout"], flush=True)

    if "sac" in args.parts:  # SAC alone (model-free): SACPolicy.learn, the update MOPOPolicy.learn calls
        from offlinerlkit.policy import SACPolicy

        for _ in range(10):
            SACPolicy.learn(policy, real_buffer.sample(256))
        out["loadavg"]["sac"] = os.getloadavg()[0]
        t0 = time.perf_counter()
        for _ in range(args.sac_steps):
            SACPolicy.learn(policy, real_buffer.sample(256))
        secs = time.perf_counter() - t0
        out["sac"] = {"steps": args.sac_steps, "seconds": secs, "updates_per_second": args.sac_steps / secs}
        print("sac", out["sac"], flush=True)

    if "mstep" in args.parts:
        stamps = []
        real_tqdm = mb_policy_trainer.tqdm

        class timed_tqdm:  # the timer patch: a timestamp per step of the trainer's loop (a silent progress bar)
            def __init__(self, iterable, **kw):
                self.bar = real_tqdm(iterable, disable=True, **kw)

            def __iter__(self):
                for item in self.bar:
                    stamps.append(time.perf_counter())
                    yield item
                stamps.append(time.perf_counter())

            def set_postfix(self, *a, **kw):
                pass

        mb_policy_trainer.tqdm = timed_tqdm
        trainer = MBPolicyTrainer(policy=policy, eval_env=_EndEnv(), real_buffer=real_buffer, fake_buffer=fake_buffer,
                                  logger=logger, rollout_setting=(1000, 50000, 5), epoch=1,
                                  step_per_epoch=args.mstep_steps, batch_size=256, real_ratio=0.05, eval_episodes=1)
        out["loadavg"]["mstep"] = os.getloadavg()[0]
        try:
            trainer.train()
        except _StopRun:
            pass
        secs = stamps[-1] - stamps[0]
        out["mstep"] = {"steps": args.mstep_steps, "rollouts": (args.mstep_steps + 999) // 1000, "seconds": secs,
                        "updates_per_second": args.mstep_steps / secs}
        print("mstep", out["mstep"], flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
