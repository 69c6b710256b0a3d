"""Configuration of the probabilistic dynamics ensemble (method.md [M7]) and its presets."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

Activation = Literal["tanh", "relu", "silu", "elu", "gelu"]
"""Hidden activations of the dynamics and error models."""

from wme.early_stopping import EarlyStoppingConfig
from wme.precision import check_precision, Precision


@dataclasses.dataclass(frozen=True)
class EnsembleConfig(EarlyStoppingConfig):
    """Gaussian MLP ensemble predicting (r, delta s) (or delta s alone when the reward is known).

    Defaults are the paper's D4RL ensemble (experiments.md [E0]: 7 members, 5 elites, 6 x 256 SiLU,
    Adam lr 1e-3, batch 512, 10% hold-out, patience 5). The optimiser and early-stopping fields
    come from wme.early_stopping.EarlyStoppingConfig; the held-out rows (none with holdout_fraction 0:
    then the training rows) also select the elites, and patience must run out for every member.
    """

    num_members: int = 7
    """E, the number of independently initialised members (trained at once with vmap)."""
    num_elites: int = 5
    """Members with the lowest held-out loss kept as elites (used by step and mixtures)."""
    hidden_sizes: tuple[int, ...] = (256, 256, 256, 256, 256, 256)
    """Widths of the hidden layers (depth = len)."""
    activation: Activation = "silu"
    """Hidden activation (silu = swish)."""
    learn_reward: bool = True
    """Predict the reward jointly (target (r, delta s)); False when a reward function is given."""
    state_independent_logvar: bool = False
    """Learn one log-variance vector per member instead of an input-dependent head."""
    max_logvar_init: float = 0.5
    """Initial learned upper soft bound of the log-variance (normalised target units)."""
    min_logvar_init: float = -10.0
    """Initial learned lower soft bound of the log-variance (normalised target units)."""
    logvar_bound_coef: float = 0.01
    """Coefficient of sum(max_logvar) - sum(min_logvar) added to the loss (PETS/MBPO)."""
    weight_decay: float = 1e-5
    """L2 penalty on the dense kernels added to the gradient (PyTorch-Adam style weight decay)."""
    min_rel_improvement: float = 0.0
    """A held-out loss counts as improved when (best - new) / |best| exceeds this."""
    max_holdout: int = 5000
    """Cap on the number of held-out rows."""
    epochs_per_chunk: Optional[int] = None
    """Epochs fused in one jitted lax.scan call (None: about 4096 gradient steps per call)."""
    normalize_inputs: bool = True
    """Standardise (s, a) with statistics of the training rows."""
    normalize_targets: bool = True
    """Standardise targets; log_prob is still reported in original units (Jacobian added)."""
    stopping: Literal["best", "authors"] = "best"
    """Early-stopping rule. "best": keep each member's best held-out parameters, stop once no member has
    improved on its best for ``patience`` epochs (the initial parameters' score is the first best), elites
    by best held-out loss. "authors" (numahha/wmopo ``d4rl_experiments/model_env/model_dyna_nn_torch.py``):
    the first epoch always improves (best starts at +inf), epochs before the (patience + 2)-th never count
    against the patience (so at least 2 patience + 1 epochs), the LAST parameters are kept and the elites
    are the members of lowest hold-out loss in the last epoch."""
    weight_decay_scale: Literal["per_member", "authors"] = "per_member"
    """How ``weight_decay`` is normalised against the data term. "per_member": member e's loss is
    mean_b w_b NLL_e + (weight_decay / 2) ||kernels_e||^2 (NLL summed over the D output dimensions).
    "authors" (``model_dyna_nn_torch.py``): the loss is mean over members x rows x output dimensions of
    w (err^2 exp(-logvar) + logvar) + (weight_decay / 2) sum_e ||kernels_e||^2, whose gradient is that of
    the per-member loss with weight_decay x E D / 2 (E members, D output dimensions): applied so (Adam
    ignores the overall scale)."""
    precision: Precision = "auto"
    """Matrix products of the hidden-to-hidden layers: auto (bf16 where the hardware multiplies bfloat16
    natively, float32 elsewhere; wme.precision.resolve_precision), bf16 (bfloat16 inputs, float32
    accumulation; parameters, losses and optimiser state float32) or float32. The pendulum preset, whose one
    hidden layer has nothing to round, says float32."""

    def __post_init__(self):
        check_precision(self.precision)


def pendulum_model_config(**overrides) -> EnsembleConfig:
    """The authors' pendulum model (experiments.md [E0]): ONE hidden layer of 8 tanh units predicting
    delta s, state-independent learned log-variance, Adam lr 5e-4, batch 32, weight decay
    1e-4, early stop after 20 epochs without improvement, up to 50,000 epochs (ERM)."""
    base = EnsembleConfig(
        num_members=1,
        num_elites=1,
        hidden_sizes=(8,),
        activation="tanh",
        learn_reward=False,
        state_independent_logvar=True,
        learning_rate=5e-4,
        weight_decay=1e-4,
        batch_size=32,
        max_epochs=50_000,
        patience=20,
        precision="float32",
    )
    return dataclasses.replace(base, **overrides)


def mopo_model_config(**overrides) -> EnsembleConfig:
    """MOPO/MBPO's ensemble: 7 members (5 elites) of 4 x 200 swish units, lr 1e-3, batch 256."""
    base = EnsembleConfig(hidden_sizes=(200, 200, 200, 200), activation="silu", batch_size=256)
    return dataclasses.replace(base, **overrides)


def paper_d4rl_model_config(**overrides) -> EnsembleConfig:
    """The paper's D4RL ensemble (experiments.md [E0]): 7 members (5 elites), 6 x 256 SiLU, batch 512."""
    return dataclasses.replace(EnsembleConfig(), **overrides)


PRESETS = {
    "pendulum": pendulum_model_config,
    "mopo": mopo_model_config,
    "paper": paper_d4rl_model_config,
}


def model_preset(name: str, **overrides) -> EnsembleConfig:
    """Look up a named model preset ("pendulum", "mopo", "paper")."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name](**overrides)
