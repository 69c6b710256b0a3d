"""SAC agent: configuration, state, the jitted update and scan-fused multi-step updates.

One gradient step (Haarnoja et al., 2018b; twin critics, target networks, automatic
entropy tuning) updates, in this order: the critics (soft Bellman residual), the actor
(with the freshly updated critics), log alpha (towards ``target_entropy``), then the
target critics by Polyak averaging with rate ``tau``.

The same update serves online training in a real environment (``wme.agents.sac.online``)
and training inside a learned model (policy optimisation): the caller supplies
``sample_fn(key, data) -> batch``, which ``make_train_steps`` calls inside a
``lax.scan`` so that ``num_steps`` gradient steps are one compiled call.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from typing import Annotated, Any, Callable, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro

from wme.agents.sac.losses import make_losses
from wme.agents.sac.networks import TanhGaussianActor, TwinCritic, sample_tanh_gaussian
from wme.precision import check_precision, without_float32_precision, Precision
from wme.types import ParametricPolicy


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (defaults: Haarnoja et al. 2018b / CleanRL MuJoCo settings)."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    """hidden layer widths of the actor and of each critic"""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor"""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics"""
    alpha_lr: Annotated[float, tyro.conf.arg(name="temperature_lr")] = 3e-4
    """Adam learning rate of the log temperature"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """Polyak rate of the target critics"""
    batch_size: int = 256
    """minibatch size per gradient step"""
    init_alpha: Annotated[float, tyro.conf.arg(name="temperature")] = 1.0
    """entropy temperature (its initial value when learned; not the weight power alpha of wme)"""
    target_entropy: float | None = None
    """entropy target; None means -action_dim"""
    auto_alpha: Annotated[bool, tyro.conf.arg(name="learn_temperature")] = True
    """learn the temperature towards the entropy target; off keeps it fixed"""
    precision: Precision = "float32"
    """matrix products of the hidden-to-hidden layers of the actor and critics: float32, or bf16
    (bfloat16 inputs, float32 accumulation; parameters, losses and optimiser states float32; wme.precision)"""

    def __post_init__(self):
        check_precision(self.precision)


def sac_config_dict(config: SACConfig) -> dict:
    """``SACConfig`` as a JSON-ready dict (hidden_sizes a list). ``precision`` is left out while it
    is the default float32 (``wme.precision.without_float32_precision``), so run configs written before
    the field existed compare equal."""
    d = dataclasses.asdict(config)
    d["hidden_sizes"] = list(config.hidden_sizes)
    return without_float32_precision(d)


class SACState(NamedTuple):
    actor_params: Any
    critic_params: Any
    target_params: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    steps: jax.Array


@dataclasses.dataclass(frozen=True)
class SACSpec:
    """What the update needs besides the state: sizes, bounds and the config (hashable)."""

    obs_dim: int
    action_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    config: SACConfig = SACConfig()

    @property
    def action_scale(self) -> np.ndarray:
        """(A,) float32 numpy (a constant, safe to capture in cached traced functions)."""
        return ((np.asarray(self.action_high, np.float64) - np.asarray(self.action_low, np.float64)) / 2.0).astype(np.float32)

    @property
    def action_bias(self) -> np.ndarray:
        return ((np.asarray(self.action_high, np.float64) + np.asarray(self.action_low, np.float64)) / 2.0).astype(np.float32)

    @property
    def target_entropy(self) -> float:
        te = self.config.target_entropy
        return -float(self.action_dim) if te is None else float(te)

    @property
    def actor(self) -> TanhGaussianActor:
        return TanhGaussianActor(tuple(self.config.hidden_sizes), self.action_dim, self.config.precision)

    @property
    def critic(self) -> TwinCritic:
        return TwinCritic(tuple(self.config.hidden_sizes), precision=self.config.precision)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["config"] = sac_config_dict(self.config)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SACSpec":
        cfg = dict(d["config"])
        cfg["hidden_sizes"] = tuple(cfg["hidden_sizes"])
        return cls(
            obs_dim=int(d["obs_dim"]),
            action_dim=int(d["action_dim"]),
            action_low=tuple(float(x) for x in d["action_low"]),
            action_high=tuple(float(x) for x in d["action_high"]),
            config=SACConfig(**cfg),
        )


def make_spec(obs_dim: int, action_low, action_high, config: SACConfig = SACConfig()) -> SACSpec:
    low = np.broadcast_to(np.asarray(action_low, np.float64), np.shape(action_high)).reshape(-1)
    high = np.asarray(action_high, np.float64).reshape(-1)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))) or np.any(high <= low):
        raise ValueError(f"SAC needs finite action bounds with high > low, got low={low}, high={high}")
    return SACSpec(int(obs_dim), int(high.shape[0]), tuple(map(float, low)), tuple(map(float, high)), config)


def spec_for_env(env, config: SACConfig = SACConfig()) -> SACSpec:
    """SACSpec from a gymnasium env with flat Box observation and action spaces."""
    obs_shape = env.observation_space.shape
    if obs_shape is None or len(obs_shape) != 1:
        raise ValueError(f"SAC needs a flat Box observation space, got {env.observation_space}")
    return make_spec(obs_shape[0], env.action_space.low, env.action_space.high, config)


def _optimizers(config: SACConfig):
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.alpha_lr)


def init_state(key, spec: SACSpec) -> SACState:
    """Fresh parameters (Flax default initialisers) and optimiser states."""
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, spec.obs_dim), jnp.float32)
    act = jnp.zeros((1, spec.action_dim), jnp.float32)
    actor_params = spec.actor.init(k_actor, obs)
    critic_params = spec.critic.init(k_critic, obs, act)
    log_alpha = jnp.asarray(np.log(spec.config.init_alpha), jnp.float32)
    a_opt, c_opt, al_opt = _optimizers(spec.config)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_params=critic_params,
        log_alpha=log_alpha,
        actor_opt=a_opt.init(actor_params),
        critic_opt=c_opt.init(critic_params),
        alpha_opt=al_opt.init(log_alpha),
        steps=jnp.zeros((), jnp.int32),
    )


def make_update(spec: SACSpec, *, bc_weight: float = 0.0, cql_weight: float = 0.0, offline_rows: int = 0):
    """update(state, batch, key) -> (state, metrics): one SAC gradient step (pure). The batch's first
    ``offline_rows`` rows are offline data (their recorded actions), the rest model rows
    (:func:`~wme.agents.sac.losses.make_losses`). With ``bc_weight`` > 0 the actor loss has a behaviour-cloning
    term on the offline rows and the metrics a ``bc_mse``; with ``cql_weight`` > 0 the critic loss has COMBO's
    conservative term (Q lowered on the policy's actions at the model rows, raised on the offline rows' recorded
    actions) and the metrics a ``cql_gap``."""
    cfg = spec.config
    critic_loss, actor_loss, alpha_loss = make_losses(
        spec.actor, spec.critic, gamma=cfg.gamma, action_scale=spec.action_scale,
        action_bias=spec.action_bias, target_entropy=spec.target_entropy, bc_weight=bc_weight, bc_rows=offline_rows,
        cql_weight=cql_weight, cql_rows=offline_rows,
    )
    a_opt, c_opt, al_opt = _optimizers(cfg)

    def update(state: SACState, batch, key):
        k_critic, k_actor = jax.random.split(key)
        (_, c_aux), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, state.target_params, state.actor_params, state.log_alpha, batch, k_critic
        )
        c_updates, critic_opt = c_opt.update(c_grads, state.critic_opt, state.critic_params)
        critic_params = optax.apply_updates(state.critic_params, c_updates)

        (_, a_aux), a_grads = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor_params, critic_params, state.log_alpha, batch["observations"], k_actor, batch["actions"]
        )
        a_updates, actor_opt = a_opt.update(a_grads, state.actor_opt, state.actor_params)
        actor_params = optax.apply_updates(state.actor_params, a_updates)

        if cfg.auto_alpha:
            (_, al_aux), al_grad = jax.value_and_grad(alpha_loss, has_aux=True)(state.log_alpha, a_aux["log_pi"])
            al_updates, alpha_opt = al_opt.update(al_grad, state.alpha_opt, state.log_alpha)
            log_alpha = optax.apply_updates(state.log_alpha, al_updates)
        else:
            al_aux = {"alpha_loss": jnp.zeros(()), "alpha": jnp.exp(state.log_alpha)}
            alpha_opt, log_alpha = state.alpha_opt, state.log_alpha

        target_params = optax.incremental_update(critic_params, state.target_params, cfg.tau)
        metrics = {
            "critic_loss": c_aux["critic_loss"], "q_mean": c_aux["q_mean"],
            "actor_loss": a_aux["actor_loss"], "entropy": a_aux["entropy"],
            "alpha": al_aux["alpha"],
        }
        if "bc_mse" in a_aux:
            metrics["bc_mse"] = a_aux["bc_mse"]
        if "cql_gap" in c_aux:
            metrics["cql_gap"] = c_aux["cql_gap"]
        new_state = SACState(actor_params, critic_params, target_params, log_alpha,
                             actor_opt, critic_opt, alpha_opt, state.steps + 1)
        return new_state, metrics

    return update


def make_train_steps(spec: SACSpec, sample_fn: Callable, num_steps: int):
    """Jitted ``train(state, data, key) -> (state, mean metrics)`` of ``num_steps`` updates.

    ``sample_fn(key, data) -> batch`` draws one minibatch from ``data`` (any pytree:
    a replay buffer, a dataset plus model rollouts, ...). The loop is a ``lax.scan``,
    so the host sees one call per ``num_steps`` gradient steps.
    """
    update = make_update(spec)

    def body(state, inp):
        data, key = inp
        k_sample, k_update = jax.random.split(key)
        batch = sample_fn(k_sample, data)
        return update(state, batch, k_update)

    @jax.jit
    def train(state, data, key):
        keys = jax.random.split(key, num_steps)

        def step(state, k):
            return body(state, (data, k))

        state, metrics = jax.lax.scan(step, state, keys)
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    return train


# ----------------------------------------------------------------------------- policies


@functools.lru_cache(maxsize=None)
def policy_apply_fn(spec: SACSpec, deterministic: bool = False):
    """``apply(actor_params, obs (..., S), key) -> action (..., A)``, one per (spec, mode).

    Stochastic: a = scale * tanh(u) + bias with u ~ N(mean, std^2); deterministic:
    scale * tanh(mean) + bias (the key is ignored).
    """
    actor = spec.actor
    scale, bias = spec.action_scale, spec.action_bias

    def apply(actor_params, obs, key):
        obs = jnp.asarray(obs, jnp.float32)
        mean, log_std = actor.apply(actor_params, obs)
        if deterministic:
            return scale * jnp.tanh(mean) + bias
        return sample_tanh_gaussian(mean, log_std, key, scale, bias)[0]

    return apply


def make_policy(spec: SACSpec, actor_params, deterministic: bool = False) -> ParametricPolicy:
    """A JAX-traceable policy ``(obs (..., S), key) -> action (..., A)`` (see :func:`policy_apply_fn`).

    It is a :class:`~wme.types.ParametricPolicy`: model rollouts compiled for one SAC checkpoint
    are reused for every checkpoint of the same architecture.
    """
    return ParametricPolicy(policy_apply_fn(spec, bool(deterministic)), actor_params)


def policy_log_prob(spec: SACSpec, actor_params, obs, key):
    """(action, log pi(action|obs)) for a reparameterised sample; obs (B, S)."""
    mean, log_std = spec.actor.apply(actor_params, obs)
    return sample_tanh_gaussian(mean, log_std, key, spec.action_scale, spec.action_bias)


# ----------------------------------------------------------------------------- save / load

POLICY_FILE = "policy.msgpack"
SPEC_FILE = "sac_spec.json"


def save_policy(path: str, spec: SACSpec, actor_params, info: dict | None = None) -> None:
    """Write the actor parameters and the spec to directory ``path``."""
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, POLICY_FILE), "wb") as f:
        f.write(flax.serialization.to_bytes(jax.device_get(actor_params)))
    with open(os.path.join(path, SPEC_FILE), "w") as f:
        json.dump({"spec": spec.to_dict(), "info": info or {}}, f, indent=2)


def load_policy(path: str, deterministic: bool = False):
    """(policy callable, spec, actor_params, info) from a directory written by :func:`save_policy`."""
    from wme.checked_io import CorruptFileError, read_json_file, restore_msgpack

    spec_path = os.path.join(path, SPEC_FILE)
    if not os.path.isfile(spec_path):
        raise FileNotFoundError(f"no SAC policy at {path} (missing {SPEC_FILE})")
    meta = read_json_file(spec_path, "a SAC policy spec")
    try:
        spec = SACSpec.from_dict(meta["spec"])
    except (KeyError, TypeError, ValueError) as e:
        raise CorruptFileError(f"{spec_path}: not a SAC policy spec ({type(e).__name__}: {e})") from None
    template = spec.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, spec.obs_dim), jnp.float32))
    actor_params = restore_msgpack(os.path.join(path, POLICY_FILE), template,
                                   f"the actor of {spec_path} ({spec.obs_dim} obs, {spec.action_dim} actions, "
                                   f"hidden {list(spec.config.hidden_sizes)})")
    return make_policy(spec, actor_params, deterministic), spec, actor_params, meta.get("info", {})


def state_to_bytes(state: SACState) -> bytes:
    return flax.serialization.to_bytes(jax.device_get(state._asdict()))


def state_from_bytes(spec: SACSpec, blob: bytes) -> SACState:
    template = init_state(jax.random.PRNGKey(0), spec)._asdict()
    return SACState(**flax.serialization.from_bytes(template, blob))


def load_state(path: str, spec: SACSpec) -> SACState:
    """A SAC state saved with :func:`state_to_bytes`, checked against ``spec`` (clear errors)."""
    from wme.checked_io import restore_msgpack

    template = init_state(jax.random.PRNGKey(0), spec)._asdict()
    return SACState(**restore_msgpack(path, template, f"a SAC state of hidden {list(spec.config.hidden_sizes)}"))


@functools.lru_cache(maxsize=None)
def jitted_policy(spec: SACSpec, deterministic: bool):
    """Compiled ``(actor_params, obs (S,) or (B, S), key) -> action`` cached per spec."""

    def act(actor_params, obs, key):
        return make_policy(spec, actor_params, deterministic)(obs, key)

    return jax.jit(act)
