"""Implicit Q-Learning in JAX (Kostrikov, Nair & Levine, ICLR 2022), update for update the algorithm of
d3rlpy's ``IQL``.

One update on a minibatch (s, a, r, s', d) of B rows (rewards already scaled), in this order:

  critics and value, one Adam over both (Q'_j: the target critics, before this update's soft update):
    y     = r + gamma (1 - d) V(s')                                   (no gradient through y)
    u     = min_j Q'_j(s, a) - V(s)
    min   sum_j mean_B (Q_j(s, a) - y)^2  +  mean_B |tau_e - 1[u < 0]| u^2          (expectile tau_e)
  actor, with V just updated:
    w     = min(exp(beta (min_j Q'_j(s, a) - V(s))), w_max)            (temperature beta, no gradient)
    min   -mean_B w log N(a; tanh(mu(s)), diag(sigma^2))
  targets: Q'_j <- tau Q_j + (1 - tau) Q'_j

mu is an MLP (S -> 256 -> 256 -> A, ReLU); log sigma = -5 + 7 sigmoid(p) with a state-independent parameter
p (A,) starting at 0; V(s) = MLP(s) -> 1 and Q_j(s, a) = MLP(concat(s, a)) -> 1; torch's default initialisation;
Adam (betas 0.9 / 0.999, eps 1e-8) for the actor, whose learning rate follows a cosine from its value to 0
over ``total_updates`` (torch's CosineAnnealingLR, stepped after every update), and for critics + value
together at a constant rate. These are d3rlpy 2.8's choices (``IQLImpl``, ``NormalPolicy`` with
``use_std_parameter``, ``GaussianDistribution``); tests/test_peers_jax.py checks the two side by side from
the same weights and minibatches. Rewards are scaled by 1000 / (max - min episode return of the data), the
paper's MuJoCo normalisation (:func:`reward_scale`). The policy's action is tanh(mu(s)).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wme.baselines.nets import critic_values, init_critics, init_mlp, mlp

MIN_LOGSTD, MAX_LOGSTD = -5.0, 2.0
"""The range of the policy's log std (d3rlpy's IQL)."""


@dataclasses.dataclass(frozen=True)
class IQLConfig:
    """IQL's settings: the paper's D4RL locomotion settings, as d3rlpy's reproduction script sets them."""

    expectile: float = 0.7
    weight_temp: float = 3.0
    """beta: the advantage's temperature in the actor's weights"""
    max_weight: float = 100.0
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = 256
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    reward_multiplier: float = 1000.0
    """rewards are scaled by reward_multiplier / (max - min episode return)"""
    hidden_sizes: tuple[int, ...] = (256, 256)
    n_critics: int = 2


def reward_scale(data, multiplier: float = 1000.0) -> float:
    """``multiplier / (max - min)`` over the data's undiscounted episode returns (d3rlpy's
    ReturnBasedRewardScaler). ValueError when all episodes have one return."""
    ret = np.asarray(data.episode_returns(), np.float64)
    span = float(ret.max() - ret.min()) if ret.size else 0.0
    if not span > 0.0:
        raise ValueError("IQL's reward scaling needs episodes of different returns; all have the same")
    return float(multiplier) / span


def _optimizers(cfg: IQLConfig, total_updates: int):
    adam = functools.partial(optax.adam, b1=0.9, b2=0.999, eps=1e-8)
    schedule = optax.cosine_decay_schedule(cfg.actor_learning_rate, max(int(total_updates), 1), alpha=0.0)
    return adam(schedule), adam(cfg.critic_learning_rate)


def init_iql(key, obs_dim: int, act_dim: int, total_updates: int, cfg: IQLConfig = IQLConfig()) -> dict:
    """The training state: actor {net, logstd}, critics (target as a copy), value, Adam states, count."""
    k_actor, k_critic, k_value = jax.random.split(key, 3)
    params = {"actor": {"net": init_mlp(k_actor, [obs_dim, *cfg.hidden_sizes, act_dim]),
                        "logstd": jnp.zeros((act_dim,), jnp.float32)},
              "critic": init_critics(k_critic, obs_dim, act_dim, cfg.hidden_sizes, cfg.n_critics),
              "value": init_mlp(k_value, [obs_dim, *cfg.hidden_sizes, 1])}
    return with_optimizers(params, total_updates, cfg)


def with_optimizers(params: dict, total_updates: int, cfg: IQLConfig) -> dict:
    """A training state from ``params`` = {"actor", "critic", "value"}: target critics copied, fresh Adam
    states, count 0."""
    a_opt, c_opt = _optimizers(cfg, total_updates)
    qv = {"q": params["critic"], "v": params["value"]}
    return {"actor": params["actor"], "critic": params["critic"], "value": params["value"],
            "critic_targ": jax.tree_util.tree_map(jnp.array, params["critic"]),
            "actor_opt": a_opt.init(params["actor"]), "critic_opt": c_opt.init(qv),
            "step": jnp.zeros((), jnp.int32)}


def policy_action(actor: dict, obs):
    """The deterministic action tanh(mu(s)): (..., S) -> (..., A)."""
    return jnp.tanh(mlp(actor["net"], obs))


def log_prob(actor: dict, obs, act):
    """log N(act; tanh(mu(s)), diag(sigma^2)) summed over the A action dimensions: (..., S), (..., A) -> (...)."""
    logstd = MIN_LOGSTD + jax.nn.sigmoid(actor["logstd"]) * (MAX_LOGSTD - MIN_LOGSTD)
    z = (act - policy_action(actor, obs)) / jnp.exp(logstd)
    return jnp.sum(-0.5 * z ** 2 - logstd - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def _value(params, obs):
    return mlp(params, obs)[..., 0]


def iql_update(cfg: IQLConfig, total_updates: int, state: dict, batch: dict, key) -> tuple[dict, dict]:
    """One IQL update (module docstring) on ``batch``; ``key`` is unused (IQL's update draws nothing).
    Returns (state, {q_loss, v_loss, actor_loss})."""
    del key
    a_opt, c_opt = _optimizers(cfg, total_updates)
    s, a, r, s2, d = batch["obs"], batch["actions"], batch["rewards"], batch["next_obs"], batch["terminals"]
    y = r + cfg.gamma * (1.0 - d) * _value(state["value"], s2)
    q_targ = jnp.min(critic_values(state["critic_targ"], s, a), axis=0)

    def critic_loss(qv):
        q_loss = jnp.sum(jnp.mean((critic_values(qv["q"], s, a) - y[None]) ** 2, axis=1))
        u = q_targ - _value(qv["v"], s)
        weight = jnp.abs(cfg.expectile - (u < 0.0).astype(jnp.float32))
        v_loss = jnp.mean(weight * u ** 2)
        return q_loss + v_loss, (q_loss, v_loss)

    qv = {"q": state["critic"], "v": state["value"]}
    (_, (q_loss, v_loss)), g = jax.value_and_grad(critic_loss, has_aux=True)(qv)
    upd, critic_opt = c_opt.update(g, state["critic_opt"], qv)
    qv = optax.apply_updates(qv, upd)

    w = jnp.minimum(jnp.exp(cfg.weight_temp * (q_targ - _value(qv["v"], s))), cfg.max_weight)

    def actor_loss(ap):
        return -jnp.mean(w * log_prob(ap, s, a))

    a_loss, ga = jax.value_and_grad(actor_loss)(state["actor"])
    upd_a, actor_opt = a_opt.update(ga, state["actor_opt"], state["actor"])
    actor = optax.apply_updates(state["actor"], upd_a)
    critic_targ = jax.tree_util.tree_map(lambda t, x: (1.0 - cfg.tau) * t + cfg.tau * x, state["critic_targ"],
                                         qv["q"])
    new = {"actor": actor, "critic": qv["q"], "value": qv["v"], "critic_targ": critic_targ,
           "actor_opt": actor_opt, "critic_opt": critic_opt, "step": state["step"] + 1}
    return new, {"q_loss": q_loss, "v_loss": v_loss, "actor_loss": a_loss}


__all__ = ["IQLConfig", "MAX_LOGSTD", "MIN_LOGSTD", "init_iql", "iql_update", "log_prob", "policy_action",
           "reward_scale", "with_optimizers"]
