"""Start states drawn uniformly from a set of rows: the empirical rho of a dataset's episode starts
(``Dataset.initial_observations``), as the ``init_fn`` of the rollouts and the reset of a model env."""

from __future__ import annotations

import jax

from wme.types import Array, InitialStateFn, PRNGKey


def draw_rows(key: PRNGKey, rows: Array, shape: tuple[int, ...] = ()) -> Array:
    """Rows of ``rows`` (M, S) drawn uniformly with replacement: ``rows[i]`` with the index array
    i = ``jax.random.randint(key, shape, 0, M)``, so the result has shape ``shape + (S,)``
    (``shape=()``: one state (S,))."""
    return rows[jax.random.randint(key, shape, 0, rows.shape[0])]


def uniform_start_sampler(rows: Array) -> InitialStateFn:
    """``init_fn(key, n) -> (n, S)``: :func:`draw_rows` of ``rows`` (M, S) with shape (n,). ``rows`` may be
    traced (a sampler built inside ``jax.jit`` from a traced array)."""

    def init_fn(key, n):
        return draw_rows(key, rows, (n,))

    return init_fn


__all__ = ["draw_rows", "uniform_start_sampler"]
