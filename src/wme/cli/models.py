"""``wme model fit`` (the ensemble by maximum likelihood, held-out NLL) and ``wme demo`` (the
embedded default job)."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Literal, Optional

import tyro
from tyro.conf import Positional

from wme.models import EnsembleConfig, model_preset

ModelPreset = Literal["pendulum", "mopo", "paper"]


@dataclasses.dataclass(frozen=True)
class ModelFit:
    """Fit the ensemble by maximum likelihood and report the held-out NLL per member. The model's
    settings (--model.FIELD) start from --preset; the defaults shown are that preset's."""

    PRESETS = ("pendulum", "mopo", "paper")
    DEFAULT_PRESET = "paper"

    data: Positional[str]
    """Dataset: a name in the cache, a file path, or a Minari id (read from $MINARI_DATASETS_PATH)."""
    preset: ModelPreset = "paper"
    """Model preset: pendulum (1 x 8 tanh), mopo (7 x 4 x 200 SiLU), paper (the authors' 7 x 6 x 256)."""
    seed: int = 0
    """PRNG seed of the fit and of the episode split."""
    test_fraction: float = 0.1
    """Fraction of episodes held out for the test NLL."""
    drop_invalid: bool = False
    """Drop rows with NaN/inf instead of failing."""
    out: Optional[str] = None
    """Directory to save the model (and fit.json) in."""
    download: bool = False
    """Download a Minari id missing from $MINARI_DATASETS_PATH (needs network)."""
    model: EnsembleConfig = EnsembleConfig()
    """The ensemble."""

    @classmethod
    def with_preset(cls, preset: str) -> "ModelFit":
        return cls(data=tyro.MISSING, preset=preset, model=model_preset(preset))

    def run(self, command: str) -> int:
        import jax

        from wme import data as wdata
        from wme import models

        if self.out:
            _check_out(self.out)  # before any work
        if self.download:
            wdata.fetch_minari(self.data)
        ds = wdata.load(self.data, drop_invalid=self.drop_invalid)
        train, holdout = ds.split_by_episodes(holdout_fraction=self.test_fraction, seed=self.seed)
        model, hist = models.fit(jax.random.PRNGKey(self.seed), train, self.model, progress=True)
        test_nll = models.evaluate_nll(model, holdout)
        result = {
            "data": self.data,
            "train_rows": train.size,
            "test_rows": holdout.size,
            "test_episodes": holdout.num_episodes,
            "test_nll_per_member": test_nll.tolist(),
            "fit": hist.to_dict(),
        }
        print(json.dumps(result, indent=2))
        if self.out:
            _publish_model(self.out, model, result)
            print(f"saved model to {self.out}")
        return 0


MODEL_FILES = {"config.json", "state.msgpack", "fit.json"}


def _check_out(out: str) -> None:
    """ValueError if ``out`` exists and holds anything but a saved model (it would be replaced whole)."""
    if os.path.exists(out):
        other = sorted(set(os.listdir(out)) - MODEL_FILES) if os.path.isdir(out) else [out]
        if other:
            raise ValueError(f"--out {out} holds other files than a saved model ({', '.join(other[:3])}); "
                             "choose a new directory")


def _publish_model(out: str, model, result: dict) -> None:
    """The model files and fit.json written whole into ``out`` (``wme.rundir.publish_dir``: a kill leaves the
    old model or the new one); an ``out`` holding anything else is refused, not replaced."""
    import glob
    import shutil

    from wme import models
    from wme.jsonio import write_json_atomic
    from wme.rundir import publish_dir, recover_dir

    recover_dir(out)
    parent, name = os.path.split(os.path.abspath(out))
    for left in glob.glob(os.path.join(glob.escape(parent), f".tmp-{glob.escape(name)}-*")):  # a killed fit's
        shutil.rmtree(left, ignore_errors=True)
    _check_out(out)

    def write(tmp):
        models.save_model(model, str(tmp))
        write_json_atomic(os.path.join(tmp, "fit.json"), result)

    publish_dir(out, write)


@dataclasses.dataclass(frozen=True)
class Demo:
    """The embedded default job: fit the paper's pendulum model on a generated offline dataset
    (no downloads) and report the held-out NLL before and after."""

    seed: int = 0
    """Seed of the generated data and of the fit."""
    max_epochs: int = 5000
    """Epoch cap of the fit (early stopping usually ends it sooner)."""

    def run(self, command: str) -> int:
        import jax
        import numpy as np

        from wme import models
        from wme.envs import generate_offline_dataset

        if self.max_epochs < 1:
            raise ValueError(f"--max-epochs must be >= 1, got {self.max_epochs}")
        t0 = time.perf_counter()
        ds = generate_offline_dataset(seed=self.seed, num_episodes=10)
        train, test = ds.split_by_episodes(holdout_fraction=0.2, seed=self.seed)
        cfg = models.pendulum_model_config(max_epochs=self.max_epochs)
        untrained, _ = models.fit(jax.random.PRNGKey(self.seed), train, cfg, max_epochs=0)
        model, hist = models.fit(jax.random.PRNGKey(self.seed), train, cfg, progress=True)
        before = float(models.evaluate_nll(untrained, test)[0])
        after = float(models.evaluate_nll(model, test)[0])
        print(f"pendulum offline data: {ds.size} transitions, {ds.num_episodes} episodes (random torque)")
        print(f"model: 1 hidden layer x 8 tanh, {hist.epochs} epochs (early stop: {hist.stopped_early})")
        print(f"held-out NLL (unseen episodes): untrained {before:.3f} -> fitted {after:.3f} nats/transition")
        print(f"done in {time.perf_counter() - t0:.1f} s")
        return 0 if np.isfinite(after) else 1
