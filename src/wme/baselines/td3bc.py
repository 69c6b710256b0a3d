"""TD3+BC in JAX (Fujimoto & Gu, NeurIPS 2021), update for update the algorithm of d3rlpy's ``TD3PlusBC``.

One update on a minibatch (s, a, r, s', d) of B rows (states standardised), at update index t (from 0):

  critics (every update):
    a' = clip(tanh(pi'(s')) + clip(sigma * eps, -c, c), -1, 1),   eps ~ N(0, I)
    y  = r + gamma (1 - d) min_j Q'_j(s', a')
    min over the two critics' parameters of  sum_j mean_B (Q_j(s, a) - y)^2
  actor and targets (when t is a multiple of ``update_actor_interval``), with the critics just updated:
    lambda = alpha / mean_B |Q_1(s, tanh(pi(s)))|   (no gradient through lambda)
    min  -lambda mean_B Q_1(s, tanh(pi(s))) + mean_{B, A} (tanh(pi(s)) - a)^2
    theta' <- tau theta + (1 - tau) theta'   for the critics and the actor

pi is an MLP (S -> 256 -> 256 -> A, ReLU) followed by tanh; Q_j(s, a) = MLP(concat(s, a)) -> 1; Adam
(betas 0.9 / 0.999, eps 1e-8) for the actor and for both critics together; torch's default initialisation;
the targets start as copies. These are d3rlpy 2.8's choices (``DDPGBaseImpl``, ``TD3Impl``,
``TD3PlusBCImpl``); tests/test_peers_jax.py checks the two side by side from the same weights and
minibatches. The policy's action is tanh(pi(s)) of the standardised state.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax

from wme.baselines.nets import critic_values, init_critics, init_mlp, mlp


@dataclasses.dataclass(frozen=True)
class TD3BCConfig:
    """TD3+BC's settings: the paper's D4RL locomotion settings, as d3rlpy's reproduction script sets them."""

    alpha: float = 2.5
    """weight of the Q term against behaviour cloning (lambda = alpha / mean |Q|)"""
    gamma: float = 0.99
    tau: float = 0.005
    """soft target update rate"""
    batch_size: int = 256
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    target_smoothing_sigma: float = 0.2
    target_smoothing_clip: float = 0.5
    update_actor_interval: int = 2
    hidden_sizes: tuple[int, ...] = (256, 256)
    n_critics: int = 2


def _optimizers(cfg: TD3BCConfig):
    adam = functools.partial(optax.adam, b1=0.9, b2=0.999, eps=1e-8)
    return adam(cfg.actor_learning_rate), adam(cfg.critic_learning_rate)


def init_td3bc(key, obs_dim: int, act_dim: int, cfg: TD3BCConfig = TD3BCConfig()) -> dict:
    """The training state: actor and critics (targets as copies), their Adam states and the update count."""
    k_actor, k_critic = jax.random.split(key)
    actor = init_mlp(k_actor, [obs_dim, *cfg.hidden_sizes, act_dim])
    critic = init_critics(k_critic, obs_dim, act_dim, cfg.hidden_sizes, cfg.n_critics)
    return with_optimizers({"actor": actor, "critic": critic}, cfg)


def with_optimizers(params: dict, cfg: TD3BCConfig) -> dict:
    """A training state from ``params`` = {"actor", "critic"}: targets copied, fresh Adam states, count 0."""
    a_opt, c_opt = _optimizers(cfg)
    return {"actor": params["actor"], "critic": params["critic"],
            "actor_targ": jax.tree_util.tree_map(jnp.array, params["actor"]),
            "critic_targ": jax.tree_util.tree_map(jnp.array, params["critic"]),
            "actor_opt": a_opt.init(params["actor"]), "critic_opt": c_opt.init(params["critic"]),
            "step": jnp.zeros((), jnp.int32)}


def policy_action(actor: list, obs):
    """tanh(pi(s)): (..., S) standardised states -> (..., A) actions in [-1, 1]."""
    return jnp.tanh(mlp(actor, obs))


def _soft(targ, p, tau):
    return jax.tree_util.tree_map(lambda t, x: (1.0 - tau) * t + tau * x, targ, p)


def td3bc_update(cfg: TD3BCConfig, state: dict, batch: dict, key) -> tuple[dict, dict]:
    """One TD3+BC update (module docstring) on ``batch`` (B rows); returns (state, {critic_loss, actor_loss,
    bc_loss}) with the actor's losses 0 at updates that skip the actor."""
    a_opt, c_opt = _optimizers(cfg)
    s, a, r, s2, d = batch["obs"], batch["actions"], batch["rewards"], batch["next_obs"], batch["terminals"]
    noise = jnp.clip(cfg.target_smoothing_sigma * jax.random.normal(key, a.shape), -cfg.target_smoothing_clip,
                     cfg.target_smoothing_clip)
    a2 = jnp.clip(policy_action(state["actor_targ"], s2) + noise, -1.0, 1.0)
    y = r + cfg.gamma * (1.0 - d) * jnp.min(critic_values(state["critic_targ"], s2, a2), axis=0)

    def critic_loss(cp):
        return jnp.sum(jnp.mean((critic_values(cp, s, a) - y[None]) ** 2, axis=1))

    c_loss, g = jax.value_and_grad(critic_loss)(state["critic"])
    upd, critic_opt = c_opt.update(g, state["critic_opt"], state["critic"])
    critic = optax.apply_updates(state["critic"], upd)

    def actor_loss(ap):
        pi = policy_action(ap, s)
        q = critic_values(critic, s, pi)[0]
        lam = cfg.alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q)))
        bc = jnp.mean((a - pi) ** 2)
        return -lam * jnp.mean(q) + bc, bc

    def with_actor(_):
        (loss, bc), ga = jax.value_and_grad(actor_loss, has_aux=True)(state["actor"])
        upd_a, actor_opt = a_opt.update(ga, state["actor_opt"], state["actor"])
        actor = optax.apply_updates(state["actor"], upd_a)
        return (actor, actor_opt, _soft(state["actor_targ"], actor, cfg.tau),
                _soft(state["critic_targ"], critic, cfg.tau), loss, bc)

    def without_actor(_):
        zero = jnp.zeros((), jnp.float32)
        return state["actor"], state["actor_opt"], state["actor_targ"], state["critic_targ"], zero, zero

    actor, actor_opt, actor_targ, critic_targ, a_loss, bc = jax.lax.cond(
        state["step"] % cfg.update_actor_interval == 0, with_actor, without_actor, None)
    new = {"actor": actor, "critic": critic, "actor_targ": actor_targ, "critic_targ": critic_targ,
           "actor_opt": actor_opt, "critic_opt": critic_opt, "step": state["step"] + 1}
    return new, {"critic_loss": c_loss, "actor_loss": a_loss, "bc_loss": bc}


__all__ = ["TD3BCConfig", "init_td3bc", "policy_action", "td3bc_update", "with_optimizers"]
