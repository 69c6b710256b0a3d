"""The peer algorithms of ``wme bench peers``: d3rlpy's TD3+BC, IQL and CQL with each one's published settings.

Each entry of :data:`PEER_SETTINGS` names the paper and lists the settings used, which are those of the
paper's MuJoCo (D4RL locomotion) experiments as d3rlpy's own reproduction scripts set them; everything not
listed is d3rlpy 2.8's default (2 x 256 ReLU networks, Adam, gamma 0.99, tau 0.005, two critics):

- ``td3bc`` (Fujimoto & Gu, NeurIPS 2021): pi = argmax_pi E[lambda Q(s, pi(s)) - (pi(s) - a)^2] with
  lambda = alpha / mean|Q|, alpha 2.5; states standardised by the data's mean and std; batch 256, learning
  rates 3e-4, target smoothing N(0, 0.2^2) clipped at 0.5, actor updated every second step.
- ``iql`` (Kostrikov, Nair & Levine, ICLR 2022): V by expectile regression (expectile 0.7) on Q, the actor by
  advantage-weighted regression with weights exp(3.0 A) (temperature 3.0) capped at 100; rewards scaled by
  1000 / (max episode return - min episode return) of the data (d3rlpy's ReturnBasedRewardScaler, the paper's
  MuJoCo normalisation); the actor's learning rate follows a cosine schedule to 0 over the run's updates;
  batch 256, learning rates 3e-4.
- ``cql`` (Kumar et al., NeurIPS 2020): SAC with the conservative penalty of weight 5.0 and a fixed penalty
  (no Lagrangian: alpha learning rate 0), 3 x 256 networks, actor learning rate 1e-4, critic 3e-4, 10 sampled
  actions per state for the log-sum-exp, batch 256.

Needs the optional extra ``pip install 'wme[fqe]'`` (d3rlpy and the CPU build of torch).
"""

from __future__ import annotations

from typing import Literal, get_args

from wme.baselines.fqe import _import_d3rlpy

PeerName = Literal["td3bc", "iql", "cql"]
"""The peer algorithms ``wme bench peers`` knows."""

PEERS: tuple[str, ...] = get_args(PeerName)

PEERS_EXTRA_HINT = "wme bench peers needs the optional extra: pip install 'wme[fqe]' (d3rlpy and torch)"

PEER_SETTINGS: dict[str, dict] = {
    "td3bc": {"paper": "Fujimoto & Gu (NeurIPS 2021), A Minimalist Approach to Offline Reinforcement Learning",
              "d3rlpy": "TD3PlusBCConfig", "alpha": 2.5, "observation_scaler": "standard", "batch_size": 256,
              "actor_learning_rate": 3e-4, "critic_learning_rate": 3e-4, "target_smoothing_sigma": 0.2,
              "target_smoothing_clip": 0.5, "update_actor_interval": 2},
    "iql": {"paper": "Kostrikov, Nair & Levine (ICLR 2022), Offline Reinforcement Learning with Implicit Q-Learning",
            "d3rlpy": "IQLConfig", "expectile": 0.7, "weight_temp": 3.0, "max_weight": 100.0,
            "reward_scaler": "return_based x 1000", "actor_lr_schedule": "cosine to 0 over the run's updates",
            "batch_size": 256, "actor_learning_rate": 3e-4, "critic_learning_rate": 3e-4},
    "cql": {"paper": "Kumar, Zhou, Tucker & Levine (NeurIPS 2020), Conservative Q-Learning for Offline RL",
            "d3rlpy": "CQLConfig", "conservative_weight": 5.0, "alpha_learning_rate": 0.0,
            "hidden_sizes": [256, 256, 256],
            "actor_learning_rate": 1e-4, "critic_learning_rate": 3e-4, "temp_learning_rate": 1e-4,
            "n_action_samples": 10, "batch_size": 256},
}
"""Per peer: its paper and the settings :func:`make_peer` gives d3rlpy (recorded in every cell)."""


def import_peers():
    """(d3rlpy, torch); ImportError with :data:`PEERS_EXTRA_HINT` when the optional extra is missing."""
    try:
        return _import_d3rlpy()
    except ImportError as e:
        raise ImportError(PEERS_EXTRA_HINT) from e


def check_peers(names) -> tuple[str, ...]:
    """``names`` as a tuple, ValueError naming an unknown one (before anything is imported or run)."""
    names = tuple(names)
    if not names:
        raise ValueError("give at least one peer algorithm (--algos)")
    for n in names:
        if n not in PEERS:
            raise ValueError(f"unknown peer algorithm {n!r}; choose from {', '.join(PEERS)}")
    return names


def make_peer(name: str, total_updates: int, device: str = "cpu:0"):
    """The d3rlpy algorithm ``name`` (not yet built: :func:`wme.bench.peers.cell.build_peer` fits its scalers and
    networks on the data) with :data:`PEER_SETTINGS`; ``total_updates``: the run's length (IQL's cosine
    schedule spans it)."""
    check_peers([name])
    d3rlpy, _ = import_peers()
    s = PEER_SETTINGS[name]
    common = dict(batch_size=s["batch_size"], actor_learning_rate=s["actor_learning_rate"],
                  critic_learning_rate=s["critic_learning_rate"])
    if name == "td3bc":
        cfg = d3rlpy.algos.TD3PlusBCConfig(
            alpha=s["alpha"], target_smoothing_sigma=s["target_smoothing_sigma"],
            target_smoothing_clip=s["target_smoothing_clip"], update_actor_interval=s["update_actor_interval"],
            observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(), **common)
    elif name == "iql":
        schedule = d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=int(total_updates))
        cfg = d3rlpy.algos.IQLConfig(
            expectile=s["expectile"], weight_temp=s["weight_temp"], max_weight=s["max_weight"],
            reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
            actor_optim_factory=d3rlpy.optimizers.AdamFactory(lr_scheduler_factory=schedule), **common)
    else:
        encoder = d3rlpy.models.encoders.VectorEncoderFactory(list(s["hidden_sizes"]))
        cfg = d3rlpy.algos.CQLConfig(
            conservative_weight=s["conservative_weight"], alpha_learning_rate=s["alpha_learning_rate"],
            temp_learning_rate=s["temp_learning_rate"], n_action_samples=s["n_action_samples"],
            actor_encoder_factory=encoder, critic_encoder_factory=encoder, **common)
    return cfg.create(device=device)


__all__ = ["PEERS", "PEERS_EXTRA_HINT", "PEER_SETTINGS", "PeerName", "check_peers", "import_peers", "make_peer"]
