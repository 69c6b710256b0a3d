"""The M-step settings every short ``wme train`` run of the suite uses (the snapshot, selection, kill-and-resume
and ``wme.train`` tests): two 30-iteration evaluation chunks per M-step over the smoke preset's other
settings. One set for all of them, so that the M-step chunk is one XLA program, compiled once per session and
read from the persistent compilation cache by every later process (``learning_starts`` and SAC's ``tau`` are
compiled into it: a test that changes them compiles its own)."""

TRAIN_OVERRIDES = dict(mstep_steps=60, eval_interval=30)
"""Keyword overrides of ``optimization_preset("smoke")`` / ``wme.train``."""

TRAIN_ARGS = [a for k, v in TRAIN_OVERRIDES.items() for a in (f"--{k}", str(v))]
"""The same as ``wme train`` options."""
