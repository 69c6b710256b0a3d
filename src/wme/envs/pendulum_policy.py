"""The target policy of the pendulum experiment (experiments.md [E1]): a swing-up controller.

The paper's target policy is a SAC policy trained in the real pendulum (true
discounted return -15.7). We ship a hand-built controller instead (experiments.md [E1] allows
either). It has three parts, chosen per state:

1. **Hold** (LQR): inside the catch zone ``|th| < catch_angle`` and
   ``|thdot| < catch_velocity`` the torque is ``u = -K (th, thdot)``, saturated at
   2.5, with ``K`` the discrete-time LQR gain of the dynamics of
   :func:`wme.envs.pendulum.pendulum_step` linearised at the upright state::

       x' = A x + B u,  A = [[1 + 15 dt^2, dt (1 - 0.03 dt)], [15 dt, 1 - 0.03 dt]],
                        B = [[3 dt^2], [3 dt]],            dt = 0.1,

   cost ``sum x^T diag(lqr_q) x + lqr_r u^2`` (defaults give K ~ (8.46, 1.79)).

2. **Swing** (``method="value_iteration"``, the default): outside the catch zone the
   action is greedy with respect to a value function of the real pendulum computed
   once by value iteration on a grid (bilinear interpolation, discrete torque levels,
   ``gamma = 0.99``, reward of experiments.md [E0]):
   ``u = argmax_a V(pendulum_step(s, a))``. The dynamics and the reward are symmetric
   under ``(th, thdot, u) -> (-th, -thdot, -u)``, so the grid covers
   ``th in [vi_th_min, vi_th_max]`` only and states with ``th < 0`` are mirrored.
   The grid takes about 2 s to compute (once per configuration, cached).

3. **Energy fallback** (``method="energy"``, and outside the value-iteration grid):
   with ``s = sign(th)`` and the "full torque toward 0" invariant
   ``H = thdot^2 / 2 + 15 cos th + 7.5 |th|`` (exactly conserved by the undamped
   continuous dynamics under ``u = -2.5 s``), the pendulum can coast to the top at
   ``th = 0`` under ``u = -2.5 s`` once ``H >= H_go = 15 cos(pi/6) + 7.5 pi/6 +
   2 pi 7.5 n + energy_margin`` (the barrier ``max V`` at ``|th| = pi/6``; ``n`` =
   number of tops between ``th`` and 0). Rule: if ``H >= H_go``: push toward 0
   (moving away from 0: ``u = -2.5 s``; moving toward 0: ``u = clip(energy_gain
   (energy_target - E)) sign(thdot)`` with ``E = thdot^2/2 + 15 cos th``);
   otherwise pump in the direction of motion, ``u = 2.5 sign(thdot)``.
   Because the approach to the top always happens in the direction of decreasing
   ``|th|``, the pendulum ends at ``th = 0`` exactly, not at ``+-2 pi``.

Measured discounted returns (``true_return(policy, jax.random.PRNGKey(0))``: 100
evaluation episodes, CPU float32; mean +- standard error): value iteration
-13.97 +- 0.26 (every episode ends within ``|th| < 0.1, |thdot| < 0.5``; the
paper's SAC policy: -15.7); energy rule -16.33 +- 0.47; value iteration with
``noise_std = 0.5``: -16.50 +- 0.50; zero torque: -86.56 +- 0.01.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from wme.envs.pendulum import (
    DAMPING,
    DT,
    GAMMA,
    GRAVITY,
    LENGTH,
    MAX_TORQUE,
    pendulum_reward,
    pendulum_step,
)
from wme.types import Array, Policy, PRNGKey

_G = 3.0 * GRAVITY / (2.0 * LENGTH)  # 15: gravity coefficient of the angular acceleration
_TORQUE_GAIN = 3.0  # angular acceleration per unit torque
_TH_BARRIER = float(np.arcsin(_TORQUE_GAIN * MAX_TORQUE / _G))  # pi/6: where 15 sin th = 7.5
_V_BARRIER = float(_G * np.cos(_TH_BARRIER) + _TORQUE_GAIN * MAX_TORQUE * _TH_BARRIER)  # ~16.9


@dataclasses.dataclass(frozen=True)
class SwingUpConfig:
    """Constants of the swing-up controller (module docstring explains each part)."""

    method: str = "value_iteration"
    """``"value_iteration"`` (grid value function, best return) or ``"energy"`` (closed-form rule)."""
    noise_std: float = 0.0
    """Std of Gaussian noise added to the torque before clipping (0 = deterministic)."""
    lqr_q: tuple[float, float] = (1.0, 0.1)
    """LQR state cost diag(q_th, q_thdot)."""
    lqr_r: float = 1.0
    """LQR torque cost."""
    catch_angle: float = 0.5
    """The LQR is used when |th| < catch_angle ..."""
    catch_velocity: float = 6.0
    """... and |thdot| < catch_velocity."""
    energy_margin: float = 4.5
    """Energy rule: extra H above the barrier value before heading for the top."""
    energy_target: float = 20.0
    """Energy rule: energy E aimed at while moving toward the top (15 = exactly upright at rest)."""
    energy_gain: float = 0.5
    """Energy rule: proportional gain on (energy_target - E) while moving toward the top."""
    vi_th_min: float = -1.5
    """Value iteration grid: smallest angle (after mirroring th >= 0; negative for a margin)."""
    vi_th_max: float = 2.0 * np.pi + 1.5
    """Value iteration grid: largest angle (beyond it the energy rule is used)."""
    vi_thdot_max: float = 12.0
    """Value iteration grid: |thdot| bound (beyond it the energy rule is used)."""
    vi_num_th: int = 301
    """Value iteration grid: number of angle nodes."""
    vi_num_thdot: int = 241
    """Value iteration grid: number of velocity nodes."""
    vi_num_actions: int = 5
    """Number of evenly spaced torque levels in [-2.5, 2.5] (value iteration and greedy step)."""
    vi_iterations: int = 400
    """Value-iteration sweeps (the greedy policy no longer changes after ~100 on the default grid)."""
    vi_outside_value: float = -1.0 / (1.0 - GAMMA)
    """Value given to states outside the grid (the worst possible discounted value)."""

    def __post_init__(self):
        if self.method not in ("value_iteration", "energy"):
            raise ValueError(f"method must be 'value_iteration' or 'energy', got {self.method!r}")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        if self.vi_num_th < 2 or self.vi_num_thdot < 2 or self.vi_num_actions < 2:
            raise ValueError("the value-iteration grid needs >= 2 nodes per axis and >= 2 actions")


# --------------------------------------------------------------------------------------
# LQR
# --------------------------------------------------------------------------------------
def linearised_dynamics() -> tuple[np.ndarray, np.ndarray]:
    """``(A (2, 2), B (2, 1))`` of :func:`pendulum_step` linearised at (0, 0) (float64)."""
    a22 = 1.0 - DAMPING * DT
    a = np.array([[1.0 + _G * DT**2, DT * a22], [_G * DT, a22]])
    b = np.array([[_TORQUE_GAIN * DT**2], [_TORQUE_GAIN * DT]])
    return a, b


def lqr_gain(q: tuple[float, float] = (1.0, 0.1), r: float = 1.0, iterations: int = 10_000) -> np.ndarray:
    """Discrete-time infinite-horizon LQR gain ``K (2,)`` (``u = -K x``), Riccati iteration."""
    a, b = linearised_dynamics()
    qm, rm = np.diag(np.asarray(q, float)), np.array([[float(r)]])
    p = qm.copy()
    for _ in range(iterations):
        k = np.linalg.solve(rm + b.T @ p @ b, b.T @ p @ a)
        p_new = qm + a.T @ p @ (a - b @ k)
        if np.allclose(p_new, p, rtol=1e-12, atol=1e-12):
            p = p_new
            break
        p = p_new
    return np.linalg.solve(rm + b.T @ p @ b, b.T @ p @ a)[0]


# --------------------------------------------------------------------------------------
# Energy rule
# --------------------------------------------------------------------------------------
def _energy_action(obs: Array, cfg: SwingUpConfig) -> Array:
    """Energy-pumping torque ``(...,)`` (module docstring, part 3); unsaturated by design (|u| <= 2.5)."""
    th, thdot = obs[..., 0], obs[..., 1]
    s = jnp.where(th >= 0, 1.0, -1.0)
    ath = jnp.abs(th)
    energy = 0.5 * thdot**2 + _G * jnp.cos(th)
    h = energy + _TORQUE_GAIN * MAX_TORQUE * ath
    n_tops = jnp.maximum(jnp.floor((ath - _TH_BARRIER) / (2.0 * jnp.pi)), 0.0)
    h_go = _V_BARRIER + _TORQUE_GAIN * MAX_TORQUE * 2.0 * jnp.pi * n_tops + cfg.energy_margin
    d = jnp.where(thdot >= 0, 1.0, -1.0)
    toward = d * s < 0
    u_go = jnp.where(toward,
                     jnp.clip(cfg.energy_gain * (cfg.energy_target - energy), -MAX_TORQUE, MAX_TORQUE) * d,
                     -MAX_TORQUE * s)
    return jnp.where(h >= h_go, u_go, MAX_TORQUE * d)


# --------------------------------------------------------------------------------------
# Value iteration
# --------------------------------------------------------------------------------------
def _grid_axes(cfg: SwingUpConfig) -> tuple[Array, Array]:
    th = jnp.linspace(cfg.vi_th_min, cfg.vi_th_max, cfg.vi_num_th, dtype=jnp.float32)
    thdot = jnp.linspace(-cfg.vi_thdot_max, cfg.vi_thdot_max, cfg.vi_num_thdot, dtype=jnp.float32)
    return th, thdot


def _interp_weights(states: Array, cfg: SwingUpConfig) -> tuple[Array, Array, Array]:
    """Bilinear interpolation stencil on the value grid for ``states (..., 2)``.

    Returns flat node indices ``(..., 4)``, weights ``(..., 4)`` and a mask ``(...,)``
    of states outside the grid.
    """
    nt, nv = cfg.vi_num_th, cfg.vi_num_thdot
    x = (states[..., 0] - cfg.vi_th_min) / ((cfg.vi_th_max - cfg.vi_th_min) / (nt - 1))
    y = (states[..., 1] + cfg.vi_thdot_max) / (2.0 * cfg.vi_thdot_max / (nv - 1))
    outside = (x < 0) | (x > nt - 1) | (y < 0) | (y > nv - 1)
    x = jnp.clip(x, 0.0, nt - 1.0)
    y = jnp.clip(y, 0.0, nv - 1.0)
    i = jnp.clip(jnp.floor(x).astype(jnp.int32), 0, nt - 2)
    j = jnp.clip(jnp.floor(y).astype(jnp.int32), 0, nv - 2)
    fx, fy = x - i, y - j
    base = i * nv + j
    idx = jnp.stack([base, base + nv, base + 1, base + nv + 1], axis=-1)
    w = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=-1)
    return idx, w, outside


def _interp(values: Array, states: Array, cfg: SwingUpConfig) -> Array:
    """Bilinear interpolation of ``values (num_th, num_thdot)`` at ``states (..., 2)``.

    States outside the grid get ``cfg.vi_outside_value``.
    """
    idx, w, outside = _interp_weights(states, cfg)
    v = jnp.sum(values.reshape(-1)[idx] * w, axis=-1)
    return jnp.where(outside, cfg.vi_outside_value, v)


@functools.partial(jax.jit, static_argnums=0)
def _value_iteration(cfg: SwingUpConfig) -> Array:
    th, thdot = _grid_axes(cfg)
    grid = jnp.stack(jnp.meshgrid(th, thdot, indexing="ij"), axis=-1).reshape(-1, 2)
    actions = jnp.linspace(-MAX_TORQUE, MAX_TORQUE, cfg.vi_num_actions, dtype=jnp.float32)
    nexts = jax.vmap(lambda a: pendulum_step(grid, jnp.full((grid.shape[0], 1), a)))(actions)
    idx, w, outside = _interp_weights(nexts, cfg)  # fixed stencils: (num_actions, num_nodes, 4)
    reward = pendulum_reward(grid, None)

    def sweep(v, _):
        v_next = jnp.where(outside, cfg.vi_outside_value, jnp.sum(v[idx] * w, axis=-1))
        return jnp.max(reward[None] + GAMMA * v_next, axis=0), None

    v, _ = jax.lax.scan(sweep, reward / (1.0 - GAMMA), None, length=cfg.vi_iterations)
    return v.reshape(cfg.vi_num_th, cfg.vi_num_thdot)


@functools.lru_cache(maxsize=8)
def value_table(cfg: SwingUpConfig) -> np.ndarray:
    """Value function ``(vi_num_th, vi_num_thdot)`` of the real pendulum on the grid of ``cfg``.

    Computed once per configuration (cached) by ``vi_iterations`` sweeps of
    ``V(s) <- r(s) + gamma max_a V(pendulum_step(s, a))`` with bilinear interpolation.
    Safe to call while another function is being traced (it evaluates eagerly).
    """
    # A compiled executable runs eagerly even when called while tracing, so the first
    # call may happen inside a jitted rollout without leaking tracers.
    return np.asarray(_value_iteration.lower(cfg).compile()())


def _vi_action(obs: Array, values: Array, cfg: SwingUpConfig) -> tuple[Array, Array]:
    """Greedy torque ``(...,)`` w.r.t. ``values`` and a mask ``(...,)`` of states inside the grid."""
    sgn = jnp.where(obs[..., 0] < 0, -1.0, 1.0)[..., None]
    x = obs * sgn  # mirrored state, th >= 0
    inside = (x[..., 0] <= cfg.vi_th_max) & (jnp.abs(x[..., 1]) <= cfg.vi_thdot_max)
    actions = jnp.linspace(-MAX_TORQUE, MAX_TORQUE, cfg.vi_num_actions, dtype=jnp.float32)
    nexts = jax.vmap(lambda a: pendulum_step(x, jnp.full(x.shape[:-1] + (1,), a)))(actions)
    q = _interp(values, nexts, cfg)  # (num_actions, ...)
    u = actions[jnp.argmax(q, axis=0)] * sgn[..., 0]
    return u, inside


# --------------------------------------------------------------------------------------
# The policy
# --------------------------------------------------------------------------------------
def make_swing_up_policy(noise_std: float = 0.0, *, method: str = "value_iteration",
                         config: SwingUpConfig | None = None) -> Policy:
    """Build the swing-up policy ``(obs (..., 2), key) -> action (..., 1)`` (experiments.md [E1]).

    Args:
      noise_std: std of Gaussian torque noise (added, then clipped to [-2.5, 2.5]);
        0 gives the deterministic controller (``key`` unused).
      method: ``"value_iteration"`` or ``"energy"`` (see the module docstring).
      config: full configuration; when given, ``noise_std`` and ``method`` must be
        left at their defaults (they are read from the config).

    Returns:
      a pure, jittable policy; the value table (method ``"value_iteration"``) is
      computed here, once per configuration, and closed over as a constant.
    """
    if config is None:
        config = SwingUpConfig(method=method, noise_std=float(noise_std))
    elif noise_std != 0.0 or method != "value_iteration":
        raise ValueError("pass noise_std and method inside config=SwingUpConfig(...), not both")
    cfg = config
    k_lqr = lqr_gain(cfg.lqr_q, cfg.lqr_r).astype(np.float32)
    values = value_table(cfg) if cfg.method == "value_iteration" else None  # numpy constant

    def policy(obs: Array, key: PRNGKey) -> Array:
        obs = jnp.asarray(obs, jnp.float32)
        th, thdot = obs[..., 0], obs[..., 1]
        u = _energy_action(obs, cfg)
        if values is not None:
            u_vi, inside = _vi_action(obs, jnp.asarray(values), cfg)
            u = jnp.where(inside, u_vi, u)
        u_lqr = -(k_lqr[0] * th + k_lqr[1] * thdot)
        near = (jnp.abs(th) < cfg.catch_angle) & (jnp.abs(thdot) < cfg.catch_velocity)
        u = jnp.where(near, u_lqr, u)
        if cfg.noise_std > 0:
            u = u + cfg.noise_std * jax.random.normal(key, u.shape, jnp.float32)
        return jnp.clip(u, -MAX_TORQUE, MAX_TORQUE)[..., None]

    policy.config = cfg  # type: ignore[attr-defined]
    return policy


@functools.lru_cache(maxsize=1)
def _default_policy() -> Policy:
    return make_swing_up_policy()


def swing_up_policy(obs: Array, key: PRNGKey) -> Array:
    """The default deterministic swing-up controller: ``obs (..., 2) -> torque (..., 1)``.

    Equal to ``make_swing_up_policy()`` (value iteration + LQR hold); the value table
    is built on the first call (about 2 s). ``key`` is unused.
    """
    return _default_policy()(obs, key)
