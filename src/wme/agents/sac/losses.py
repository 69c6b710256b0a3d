"""SAC losses (Haarnoja et al., 2018, "Soft Actor-Critic Algorithms and Applications").

All functions are pure; ``batch`` is a dict with observations (B, S), actions (B, A),
rewards (B,), next_observations (B, S) and dones (B,) in {0, 1} (1 = true termination;
time-limit truncations are not dones).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from wme.agents.sac.networks import sample_tanh_gaussian


def make_losses(actor, critic, *, gamma: float, action_scale, action_bias, target_entropy: float,
                bc_weight: float = 0.0, bc_rows: int = 0, cql_weight: float = 0.0, cql_rows: int = 0):
    """Returns (critic_loss, actor_loss, alpha_loss), each ``(...) -> (loss, aux dict)``.

    critic_loss(critic_params, target_params, actor_params, log_alpha, batch, key):
        y = r + gamma (1 - done) [ min_j Q'_j(s', a') - alpha log pi(a'|s') ],  a' ~ pi(.|s')
        L_Q = sum_j mean_B (Q_j(s, a) - y)^2 / 2          (soft Bellman residual, Eq. 5)
        With ``cql_weight`` beta > 0 and ``cql_rows`` R (0 < R < B), plus a conservative term that lowers Q on
        the policy's actions at the batch's rows n >= R (the M-step's model rows) and raises it on the recorded
        actions of the rows n < R (the offline rows):
        L_Q + beta sum_j [ mean_{n>=R} Q_j(s_n, a~_n) - mean_{n<R} Q_j(s_n, a_n) ],  a~_n ~ pi(.|s_n) (no
        gradient through a~): COMBO's regulariser (Yu et al., NeurIPS 2021, Eq. 2) with its sampling
        distribution mu = pi; aux ``cql_gap`` = the bracket averaged over j.
    actor_loss(actor_params, critic_params, log_alpha, obs, key, bc_actions=None):
        L_pi = mean_B [ alpha log pi(a|s) - min_j Q_j(s, a) ],  a ~ pi(.|s) reparameterised (Eq. 7)
        With ``bc_weight`` w > 0 and ``bc_rows`` R > 0, plus a behaviour-cloning term on the first R rows
        (the offline rows of the M-step's minibatches) with their recorded actions ``bc_actions`` (R, A):
        L_pi + w sg(mean_B |min_j Q_j|) mean_{n<R, k} ((mu_k(s_n) - a_nk) / scale_k)^2, mu the deterministic
        (tanh-mean) action: TD3+BC's objective (Fujimoto & Gu, NeurIPS 2021: lambda Q - (pi(s) - a)^2 with
        lambda = alpha_bc / mean |Q|, alpha_bc = 1 / w; their 2.5 is w = 0.4) with SAC's entropy term kept.
    alpha_loss(log_alpha, log_pi):
        L_alpha = -mean_B [ log_alpha (log pi + target_entropy) ]   (Eq. 18, on log alpha)
    """

    def policy_sample(actor_params, obs, key):
        mean, log_std = actor.apply(actor_params, obs)
        return sample_tanh_gaussian(mean, log_std, key, action_scale, action_bias)

    def critic_loss(critic_params, target_params, actor_params, log_alpha, batch, key):
        next_act, next_logp = policy_sample(actor_params, batch["next_observations"], key)
        q_next = critic.apply(target_params, batch["next_observations"], next_act)  # (2, B)
        v_next = jnp.min(q_next, axis=0) - jnp.exp(log_alpha) * next_logp
        y = batch["rewards"] + gamma * (1.0 - batch["dones"]) * v_next
        y = jax.lax.stop_gradient(y)
        q = critic.apply(critic_params, batch["observations"], batch["actions"])
        loss = 0.5 * jnp.sum(jnp.mean((q - y[None]) ** 2, axis=1))
        aux = {"critic_loss": loss, "q_mean": jnp.mean(q), "target_mean": jnp.mean(y)}
        if cql_weight > 0 and cql_rows > 0:
            model_obs = batch["observations"][cql_rows:]
            pi_act, _ = policy_sample(actor_params, model_obs, jax.random.fold_in(key, 1))
            q_pi = critic.apply(critic_params, model_obs, jax.lax.stop_gradient(pi_act))  # (2, B - R)
            gap = jnp.mean(q_pi, axis=1) - jnp.mean(q[:, :cql_rows], axis=1)  # (2,)
            loss = loss + cql_weight * jnp.sum(gap)
            aux.update(critic_loss=loss, cql_gap=jnp.mean(gap))
        return loss, aux

    def actor_loss(actor_params, critic_params, log_alpha, obs, key, bc_actions=None):
        mean, log_std = actor.apply(actor_params, obs)
        act, logp = sample_tanh_gaussian(mean, log_std, key, action_scale, action_bias)
        q = jnp.min(critic.apply(critic_params, obs, act), axis=0)
        alpha = jnp.exp(log_alpha)
        loss = jnp.mean(alpha * logp - q)
        aux = {"actor_loss": loss, "entropy": -jnp.mean(logp), "log_pi": logp}
        if bc_weight > 0 and bc_rows > 0:
            scale = jnp.asarray(action_scale, jnp.float32)
            mu = jnp.tanh(mean[:bc_rows]) * scale + jnp.asarray(action_bias, jnp.float32)
            mse = jnp.mean(((mu - bc_actions[:bc_rows]) / scale) ** 2)
            loss = loss + bc_weight * jax.lax.stop_gradient(jnp.mean(jnp.abs(q))) * mse
            aux.update(actor_loss=loss, bc_mse=mse)
        return loss, aux

    def alpha_loss(log_alpha, log_pi):
        loss = -jnp.mean(log_alpha * jax.lax.stop_gradient(log_pi + target_entropy))
        return loss, {"alpha_loss": loss, "alpha": jnp.exp(log_alpha)}

    return critic_loss, actor_loss, alpha_loss
