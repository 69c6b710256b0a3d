"""The probabilistic dynamics ensemble: functional members stacked on a leading axis E (method.md [M7]).

Shapes: E = members, B = batch, S = state dim, A = action dim, D = target dim
(D = 1 + S when the reward is learned: target = (r, s' - s); D = S otherwise).
All densities returned here are in ORIGINAL units (the Jacobian of the target
normaliser is included), i.e. ln P_theta(s', r | s, a) or ln P_theta(s' | s, a).
"""

from __future__ import annotations

from typing import Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from wme.data.normalizer import Normalizer
from wme.models.config import EnsembleConfig
from wme.models.losses import gaussian_nll
from wme.models.network import GaussianMLP, make_targets, model_inputs


@flax.struct.dataclass
class EnsembleModel:
    """A fitted (or freshly initialised) ensemble.

    params: pytree whose leaves have a leading member axis E.
    input_norm: Normalizer over (s, a) of dim S + A.  target_norm: Normalizer over targets, dim D.
    elites: (K,) int32 indices of elite members.
    """

    params: dict
    input_norm: Normalizer
    target_norm: Normalizer
    elites: jnp.ndarray
    config: EnsembleConfig = flax.struct.field(pytree_node=False)
    obs_dim: int = flax.struct.field(pytree_node=False)
    act_dim: int = flax.struct.field(pytree_node=False)

    @property
    def target_dim(self) -> int:
        return self.obs_dim + (1 if self.config.learn_reward else 0)

    @property
    def num_members(self) -> int:
        return self.config.num_members

    def network(self) -> GaussianMLP:
        return make_network(self.config, self.target_dim)

    def member_params(self, member: int):
        """Parameters of one member (leading axis removed)."""
        return jax.tree_util.tree_map(lambda p: p[member], self.params)

    def num_params_per_member(self) -> int:
        return int(ravel_pytree(self.member_params(0))[0].size)


def make_network(config: EnsembleConfig, target_dim: int) -> GaussianMLP:
    return GaussianMLP(
        out_dim=target_dim,
        hidden_sizes=tuple(config.hidden_sizes),
        activation=config.activation,
        state_independent_logvar=config.state_independent_logvar,
        max_logvar_init=config.max_logvar_init,
        min_logvar_init=config.min_logvar_init,
        precision=config.precision,
    )


def init_ensemble(
    key,
    obs_dim: int,
    act_dim: int,
    config: EnsembleConfig,
    input_norm: Optional[Normalizer] = None,
    target_norm: Optional[Normalizer] = None,
) -> EnsembleModel:
    """Initialise E members from E split keys (vmap over init)."""
    if config.num_elites > config.num_members or config.num_elites < 1:
        raise ValueError(
            f"num_elites={config.num_elites} must be in [1, num_members={config.num_members}]"
        )
    target_dim = obs_dim + (1 if config.learn_reward else 0)
    net = make_network(config, target_dim)
    keys = jax.random.split(key, config.num_members)
    dummy = jnp.zeros((1, obs_dim + act_dim), jnp.float32)
    params = jax.vmap(lambda k: net.init(k, dummy)["params"])(keys)
    return EnsembleModel(
        params=params,
        input_norm=input_norm or Normalizer.identity(obs_dim + act_dim),
        target_norm=target_norm or Normalizer.identity(target_dim),
        elites=jnp.arange(config.num_elites, dtype=jnp.int32),
        config=config,
        obs_dim=obs_dim,
        act_dim=act_dim,
    )


# ----------------------------------------------------------------------------------------------
# forward passes
# ----------------------------------------------------------------------------------------------

def _member_forward(net, member_params, x_norm):
    """One member on normalised inputs (B, I) -> normalised mean, logvar (B, D), bounds (D,)."""
    return net.apply({"params": member_params}, x_norm)


def forward_normalized(model: EnsembleModel, obs, actions, params=None):
    """All members on shared inputs: obs (B, S), actions (B, A) ->
    normalised (mean, logvar) of shape (E, B, D)."""
    params = model.params if params is None else params
    net = model.network()
    x = model.input_norm.normalize(model_inputs(obs, actions))
    mean, logvar, _, _ = jax.vmap(_member_forward, in_axes=(None, 0, None))(net, params, x)
    return mean, logvar


def elite_disagreement(model: EnsembleModel, obs, actions):
    """d(s, a) = max over pairs (i, j) of elites of ||mu_i(s, a) - mu_j(s, a)||_2, the means in the model's
    normalised target units (every target dimension of unit spread in the data): (B,).

    The ensemble-disagreement detector of unknown state-action pairs of MOReL (Kidambi et al., NeurIPS
    2020, "USAD"), here on the normalised means so that no target dimension dominates by its units."""
    mean, _ = forward_normalized(model, obs, actions)
    mu = mean[model.elites]  # (K, B, D)
    diff = mu[:, None] - mu[None, :]  # (K, K, B, D)
    return jnp.sqrt(jnp.max(jnp.sum(jnp.square(diff), axis=-1), axis=(0, 1)))


_elite_disagreement_jit = jax.jit(elite_disagreement)


def dataset_disagreement(model: EnsembleModel, obs, actions, batch_size: int = 65536) -> np.ndarray:
    """:func:`elite_disagreement` on N rows obs (N, S), actions (N, A), in batches: (N,) float32."""
    obs, actions = np.asarray(obs, np.float32), np.asarray(actions, np.float32)
    if obs.shape[0] == 0 or obs.shape[0] != actions.shape[0]:
        raise ValueError(f"dataset_disagreement needs N >= 1 matching rows, got {obs.shape} and {actions.shape}")
    parts = [_elite_disagreement_jit(model, jnp.asarray(obs[i:i + batch_size]), jnp.asarray(actions[i:i + batch_size]))
             for i in range(0, obs.shape[0], batch_size)]
    return np.concatenate([np.asarray(p) for p in parts]).astype(np.float32)


def predict(model: EnsembleModel, obs, actions):
    """Predictive mean and variance of the targets in original units, each (E, B, D)."""
    mean, logvar = forward_normalized(model, obs, actions)
    std = model.target_norm.std
    return model.target_norm.denormalize(mean), jnp.exp(logvar) * jnp.square(std)


def _log_prob_normalized(mean, logvar, target_norm: Normalizer, target):
    """ln N(target; denormalised Gaussian) = -NLL(normalised) - sum log std."""
    y = target_norm.normalize(target)
    return -gaussian_nll(mean, logvar, jnp.broadcast_to(y, mean.shape)) - jnp.sum(jnp.log(target_norm.std))


def log_prob(model: EnsembleModel, obs, actions, next_obs, rewards=None, params=None):
    """Per-member, per-sample log-density ln P_theta_e(s', [r] | s, a) in original units: (E, B)."""
    mean, logvar = forward_normalized(model, obs, actions, params)
    target = make_targets(model, obs, next_obs, rewards)
    return _log_prob_normalized(mean, logvar, model.target_norm, target)


def mixture_log_prob(model: EnsembleModel, obs, actions, next_obs, rewards=None):
    """ln of the uniform mixture over ELITE members: logsumexp_e lp_e - ln K. Shape (B,)."""
    lp = log_prob(model, obs, actions, next_obs, rewards)[model.elites]
    return jax.scipy.special.logsumexp(lp, axis=0) - jnp.log(lp.shape[0])


def elite_mean_log_prob(model: EnsembleModel, obs, actions, next_obs, rewards=None):
    """Mean over elites of the per-member log-density (B,)."""
    return jnp.mean(log_prob(model, obs, actions, next_obs, rewards)[model.elites], axis=0)


# ----------------------------------------------------------------------------------------------
# sampling
# ----------------------------------------------------------------------------------------------

def step(
    model: EnsembleModel,
    obs,
    actions,
    key,
    *,
    reward_fn: Optional[Callable] = None,
    member=None,
    deterministic: bool = False,
):
    """Sample s', r from the model. obs (B, S), actions (B, A) -> next_obs (B, S), reward (B,).

    member: None -> a uniformly random ELITE per sample (MBPO/MOPO style); an int -> that member.
    reward_fn(obs, actions) -> (B,) is required when the model does not learn the reward.
    """
    if not model.config.learn_reward and reward_fn is None:
        raise ValueError("this model does not learn the reward: pass reward_fn(obs, actions) -> (B,)")
    k_member, k_noise = jax.random.split(key)
    mean, logvar = forward_normalized(model, obs, actions)  # (E, B, D)
    b = obs.shape[0]
    if member is None:
        idx = jax.random.randint(k_member, (b,), 0, model.elites.shape[0])
        chosen = model.elites[idx]
    else:
        chosen = jnp.full((b,), member, dtype=jnp.int32)
    rows = jnp.arange(b)
    mu = mean[chosen, rows]
    lv = logvar[chosen, rows]
    noise = 0.0 if deterministic else jax.random.normal(k_noise, mu.shape) * jnp.exp(0.5 * lv)
    y = model.target_norm.denormalize(mu + noise)
    if model.config.learn_reward:
        reward, delta = y[:, 0], y[:, 1:]
    else:
        delta = y
        reward = reward_fn(obs, actions)
    return obs + delta, reward


def make_step_fn(model: EnsembleModel, *, reward_fn=None, member=None, deterministic=False):
    """A StepFn ``(obs, actions, key) -> (next_obs, reward)`` closing over the model."""

    def step_fn(obs, actions, key):
        return step(model, obs, actions, key, reward_fn=reward_fn, member=member, deterministic=deterministic)

    return step_fn


# ----------------------------------------------------------------------------------------------
# flat parameters of one member and per-sample gradients (needed by extended LSDG, method.md [M9])
# ----------------------------------------------------------------------------------------------

def member_log_prob_fn(model: EnsembleModel, member: int = 0):
    """Flatten one member's parameters.

    Returns (theta (P,), unravel, fn) with fn(theta (P,), obs (B,S), actions (B,A),
    next_obs (B,S), rewards (B,) or None) -> (B,) ln P_theta(s', [r] | s, a) in original units.
    """
    flat, unravel = ravel_pytree(model.member_params(member))
    net = model.network()

    def fn(theta, obs, actions, next_obs, rewards=None):
        x = model.input_norm.normalize(model_inputs(obs, actions))
        mean, logvar, _, _ = _member_forward(net, unravel(theta), x)
        target = make_targets(model, obs, next_obs, rewards)
        return _log_prob_normalized(mean, logvar, model.target_norm, target)

    return flat, unravel, fn


def per_sample_grads(model: EnsembleModel, obs, actions, next_obs, rewards=None, member: int = 0):
    """g_n = grad_theta ln P_theta(s'_n, [r_n] | s_n, a_n) for one member, flattened: (B, P)."""
    theta, _, fn = member_log_prob_fn(model, member)

    def grad_one(th, o, a, o2, r):
        return jax.grad(lambda t: fn(t, o[None], a[None], o2[None], None if r is None else r[None])[0])(th)

    if rewards is None:
        return jax.vmap(lambda o, a, o2: grad_one(theta, o, a, o2, None))(obs, actions, next_obs)
    return jax.vmap(lambda o, a, o2, r: grad_one(theta, o, a, o2, r))(obs, actions, next_obs, rewards)


def replace_member_params(model: EnsembleModel, member: int, theta) -> EnsembleModel:
    """Return a model whose member ``member`` has flat parameters ``theta`` (P,)."""
    _, unravel = ravel_pytree(model.member_params(member))
    new_member = unravel(theta)
    params = jax.tree_util.tree_map(lambda p, q: p.at[member].set(q), model.params, new_member)
    return model.replace(params=params)


# ----------------------------------------------------------------------------------------------
# save / load
# ----------------------------------------------------------------------------------------------

def _state_dict(model: EnsembleModel) -> dict:
    """The array state saved by :func:`save_model` (params, normalisers, elites)."""
    return {
        "params": model.params,
        "input_norm": {"mean": model.input_norm.mean, "std": model.input_norm.std},
        "target_norm": {"mean": model.target_norm.mean, "std": model.target_norm.std},
        "elites": model.elites,
    }


def save_model(model: EnsembleModel, path: str) -> None:
    """Write ``path/config.json`` (config, dims) and ``path/state.msgpack`` (params, normalisers, elites)."""
    from wme.models.io import write_model_files

    write_model_files(path, "config.json", {"config": model.config, "obs_dim": model.obs_dim,
                                            "act_dim": model.act_dim}, "state.msgpack", _state_dict(model))


def load_model(path: str) -> EnsembleModel:
    """Inverse of :func:`save_model`."""
    from wme.models.io import read_model_meta, read_model_state

    meta, config = read_model_meta(path, "config.json", "model", EnsembleConfig)
    template = init_ensemble(jax.random.PRNGKey(0), meta["obs_dim"], meta["act_dim"], config)
    state = read_model_state(path, "state.msgpack", _state_dict(template))
    return template.replace(
        params=state["params"],
        input_norm=Normalizer(**state["input_norm"]),
        target_norm=Normalizer(**state["target_norm"]),
        elites=jnp.asarray(state["elites"], jnp.int32),
    )
