"""The paired sign-flip test of the benchmark reports, against counts by hand."""

import numpy as np
import pytest

from wme.bench.stats import sign_flip_p


def test_sign_flip_p_counts_the_sign_vectors_by_hand():
    # d = (1, 2, 3): the 8 sign vectors give |mean| 2, 4/3, 2/3, 0, 0, 2/3, 4/3, 2: two reach the observed 2
    assert sign_flip_p([1.0, 2.0, 3.0]) == 0.25
    # all positive, n = 5: only the all-plus and all-minus vectors reach the observed mean
    assert sign_flip_p([5.0, 1.0, 2.0, 3.0, 4.0]) == 2 / 32
    # one negative of the smallest size: the two extreme vectors, and those two with the smallest d flipped
    assert sign_flip_p([32.8, -8.4, 13.5, 29.7, 14.4]) == 4 / 32
    assert sign_flip_p([1.0, -1.0]) == 1.0 and sign_flip_p([]) is None
    # past max_exact: random sign vectors estimate the same p
    assert sign_flip_p([1.0, 2.0, 3.0], max_exact=2, reps=200_000) == pytest.approx(0.25, abs=0.005)
    with pytest.raises(ValueError, match="finite"):
        sign_flip_p([1.0, np.nan])
