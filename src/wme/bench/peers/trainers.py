"""The two ways ``wme bench peers`` trains a peer: d3rlpy's own implementation (``backend="d3rlpy"``, torch on
one thread, one Python call per update) or wme's JAX one of the same algorithm (``backend="jax"``:
:mod:`wme.baselines.td3bc`, :mod:`wme.baselines.iql`, checked against d3rlpy update for update by
tests/test_peers_jax.py; the updates between two evaluations run as one compiled ``lax.scan``).

A trainer has ``train(n)`` (n more updates), ``act(obs (S,)) -> (A,)`` (the deterministic action), ``save(path,
extra)`` / ``load(path) -> extra`` (its whole state plus the cell's ``extra`` dict, written to a temporary file
and renamed; a resumed cell continues exactly as an uninterrupted one: same minibatches, same noise), and
:func:`trainer_identity` says what of the trainer goes into the cell's identity. ``STATE_FILES`` names each
backend's file.
"""

from __future__ import annotations

import functools
import io
import os
import pickle
import random
from pathlib import Path

import numpy as np

from wme.bench.peers.algos import PEER_SETTINGS, import_peers
from wme.rundir import fault_point

BACKENDS = ("d3rlpy", "jax")
"""The implementations ``wme bench peers`` can train (``--backend``)."""

STATE_FILES = {"d3rlpy": "state.pt", "jax": "state.pkl"}
"""The resume file of a cell, per backend."""

JAX_PEERS = ("td3bc", "iql")
"""The peers with a JAX implementation."""

INIT_FOLD = 2 ** 31 - 1
"""The JAX peers' networks start from ``fold_in(PRNGKey(seed), INIT_FOLD)``; their updates after n from
``fold_in(PRNGKey(seed), n)`` (:func:`wme.baselines.offline_chunk.chunk_key`), n < INIT_FOLD."""


def check_backend(backend: str, algos) -> str:
    """``backend`` if known and it implements every peer of ``algos``; ValueError naming the problem."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")
    if backend == "jax":
        missing = [a for a in algos if a not in JAX_PEERS]
        if missing:
            raise ValueError(f"the jax backend implements {', '.join(JAX_PEERS)}, not {', '.join(missing)}; "
                             "use --backend d3rlpy")
    return backend


def _publish(path: Path, write) -> None:
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    write(tmp)
    fault_point("peers-state")  # tests: a kill between writing the new state and publishing it
    os.replace(tmp, path)


class UniformSampler:
    """Minibatches of d3rlpy's ``TransitionMiniBatch`` from a wme Dataset: B row indices ~ U{0..N-1} (numpy's
    global generator), rewards and terminals as (B, 1) float32, intervals 1."""

    def __init__(self, data, batch_size: int):
        self.obs = np.asarray(data.observations, np.float32)
        self.act = np.asarray(data.actions, np.float32)
        self.rew = np.asarray(data.rewards, np.float32)[:, None]
        self.next_obs = np.asarray(data.next_observations, np.float32)
        self.term = np.asarray(data.terminals, np.float32)[:, None]
        self.batch_size = int(batch_size)

    def sample(self, d3rlpy):
        i = np.random.randint(self.obs.shape[0], size=self.batch_size)
        act = self.act[i]
        return d3rlpy.dataset.TransitionMiniBatch(
            observations=self.obs[i], actions=act, rewards=self.rew[i], next_observations=self.next_obs[i],
            next_actions=np.zeros_like(act), terminals=self.term[i],
            intervals=np.ones((self.batch_size, 1), np.float32), transitions=[])


def build_peer(name: str, data, total_updates: int):
    """The d3rlpy algorithm ``name`` (:func:`~wme.bench.peers.algos.make_peer`) with its scalers fitted on ``data``
    (d3rlpy's ``build_scalers_with_transition_picker`` on :func:`wme.baselines.fqe.to_mdp_dataset`, whose
    transitions are exactly the data's rows) and its networks created."""
    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    from wme.bench.peers.algos import make_peer
    from wme.baselines.fqe import to_mdp_dataset

    algo = make_peer(name, total_updates)
    build_scalers_with_transition_picker(algo, to_mdp_dataset(data))
    algo.create_impl((data.obs_dim,), data.act_dim)
    return algo


class D3rlpyTrainer:
    """d3rlpy's algorithm, one ``algo.update`` per minibatch of :class:`UniformSampler` (seeded by
    ``d3rlpy.seed(seed)``)."""

    backend = "d3rlpy"

    def __init__(self, algo_name: str, data, total_updates: int, seed: int):
        self.d3rlpy, self.torch = import_peers()
        self.torch.set_num_threads(1)
        self.d3rlpy.seed(int(seed))
        self.algo = build_peer(algo_name, data, total_updates)
        self.sampler = UniformSampler(data, PEER_SETTINGS[algo_name]["batch_size"])

    def train(self, n: int, on_update=None) -> None:
        for k in range(int(n)):
            self.algo.update(self.sampler.sample(self.d3rlpy))
            fault_point("peers-update")  # tests: SIGKILL after the K-th update (WME_FAULT=peers-update:K)
            if on_update is not None:
                on_update(k + 1)

    def act(self, obs):
        return self.algo.predict(obs[None])[0]

    def threads(self) -> int:
        return int(self.torch.get_num_threads())

    def save(self, path: Path, extra: dict) -> None:
        torch = self.torch
        buf = io.BytesIO()
        self.algo.impl.save_model(buf)
        state = {**extra, "grad_step": int(self.algo.grad_step), "modules": buf.getvalue(),
                 "np_rng": np.random.get_state(), "torch_rng": torch.get_rng_state(), "py_rng": random.getstate()}
        _publish(path, lambda tmp: torch.save(state, tmp))

    def load(self, path: Path) -> dict:
        state = self.torch.load(path, weights_only=False)  # the cell's own file (numpy random state inside)
        self.algo.impl.load_model(io.BytesIO(state["modules"]))
        self.algo.set_grad_step(int(state["grad_step"]))
        np.random.set_state(state["np_rng"])
        self.torch.set_rng_state(state["torch_rng"])
        random.setstate(state["py_rng"])
        return state


@functools.lru_cache(maxsize=16)
def _update_fn(update, *settings):
    """One ``functools.partial(update, *settings)`` per value of the settings, so the cells of one process share
    the compiled chunk (:func:`wme.baselines.offline_chunk.chunk_fn` caches by the function object)."""
    return functools.partial(update, *settings)


class JaxTrainer:
    """wme's JAX implementation: the updates of one ``train(n)`` call in one compiled scan whose minibatches
    and noise come from ``fold_in(PRNGKey(seed), updates so far)`` (a function of the seed and the count
    only, so a resumed run repeats an uninterrupted one)."""

    backend = "jax"

    def __init__(self, algo_name: str, data, total_updates: int, seed: int):
        import jax

        from wme.baselines import iql, td3bc
        from wme.baselines.nets import standard_scaler
        from wme.baselines.offline_chunk import device_rows

        self.jax, self.seed, self.name = jax, int(seed), algo_name
        key = jax.random.fold_in(jax.random.PRNGKey(int(seed)), INIT_FOLD)  # the initialisation's key
        if algo_name == "td3bc":
            self.cfg = td3bc.TD3BCConfig(**{k: PEER_SETTINGS["td3bc"][k] for k in (
                "alpha", "batch_size", "actor_learning_rate", "critic_learning_rate", "target_smoothing_sigma",
                "target_smoothing_clip", "update_actor_interval")})
            self.mean, self.std = standard_scaler(data.observations, "standard")
            self.rows = device_rows(data, self.mean, self.std)
            self.state = td3bc.init_td3bc(key, data.obs_dim, data.act_dim, self.cfg)
            self.update = _update_fn(td3bc.td3bc_update, self.cfg)
            self.policy = jax.jit(td3bc.policy_action)
        elif algo_name == "iql":
            s = PEER_SETTINGS["iql"]
            self.cfg = iql.IQLConfig(expectile=s["expectile"], weight_temp=s["weight_temp"],
                                     max_weight=s["max_weight"], batch_size=s["batch_size"],
                                     actor_learning_rate=s["actor_learning_rate"],
                                     critic_learning_rate=s["critic_learning_rate"])
            self.mean, self.std = standard_scaler(data.observations, "none")
            self.rows = device_rows(data, self.mean, self.std, iql.reward_scale(data, self.cfg.reward_multiplier))
            self.state = iql.init_iql(key, data.obs_dim, data.act_dim, total_updates, self.cfg)
            self.update = _update_fn(iql.iql_update, self.cfg, int(total_updates))
            self.policy = jax.jit(iql.policy_action)
        else:
            raise ValueError(f"the jax backend implements {', '.join(JAX_PEERS)}, not {algo_name!r}")
        self.step = 0

    def train(self, n: int, on_update=None) -> None:
        from wme.baselines.offline_chunk import chunk_fn, chunk_key

        run = chunk_fn(self.update, self.cfg.batch_size, int(n))
        self.state, _ = run(self.state, self.rows, chunk_key(self.seed, self.step))
        self.jax.block_until_ready(self.state)
        self.step += int(n)
        fault_point("peers-update")  # tests: SIGKILL after the K-th chunk (WME_FAULT=peers-update:K)
        if on_update is not None:
            on_update(int(n))

    def act(self, obs):
        x = (np.asarray(obs, np.float32) - self.mean) / self.std
        return np.asarray(self.policy(self.state["actor"], x), np.float32)

    def threads(self) -> int:
        return 1

    def save(self, path: Path, extra: dict) -> None:
        from wme.baselines.offline_chunk import state_bytes

        blob = pickle.dumps({**extra, "updates": self.step, "train_state": state_bytes(self.state)})
        _publish(path, lambda tmp: Path(tmp).write_bytes(blob))

    def load(self, path: Path) -> dict:
        from wme.baselines.offline_chunk import state_from_bytes

        state = pickle.loads(Path(path).read_bytes())  # the cell's own file
        self.state = state_from_bytes(self.state, state["train_state"])
        self.step = int(state["updates"])
        return state


def trainer_identity(backend: str) -> dict:
    """What of the trainer goes into a cell's identity: the sampler and the library versions (and the backend
    when it is not d3rlpy, so the cells of the d3rlpy backend keep the identity they had before there was a
    choice)."""
    if check_backend(backend, []) == "d3rlpy":
        d3rlpy, torch = import_peers()
        return {"sampler": "uniform rows, numpy", "d3rlpy": d3rlpy.__version__,
                "torch": torch.__version__.split("+")[0]}
    import jax

    return {"backend": "jax", "sampler": "uniform rows, jax.random", "jax": jax.__version__}


def make_trainer(backend: str, algo_name: str, data, total_updates: int, seed: int):
    """The trainer of ``backend`` for peer ``algo_name`` on ``data``."""
    cls = {"d3rlpy": D3rlpyTrainer, "jax": JaxTrainer}[check_backend(backend, [algo_name])]
    return cls(algo_name, data, total_updates, seed)


__all__ = ["BACKENDS", "D3rlpyTrainer", "JAX_PEERS", "JaxTrainer", "STATE_FILES", "UniformSampler", "build_peer",
           "check_backend", "make_trainer", "trainer_identity"]
