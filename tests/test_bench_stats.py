"""The benchmark reports' helpers: the paired sign-flip test against counts by hand, and the machine record."""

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


def test_machine_info_names_the_cpu_model():
    """Benchmark records name the CPU: on Linux ``platform.processor()`` is empty, so the model comes from
    /proc/cpuinfo."""
    import os

    from wme.bench.common import cpu_model, machine_info

    info = machine_info()
    assert info["cpu_model"] == cpu_model() and info["cpu_model"]
    if os.path.exists("/proc/cpuinfo"):
        names = [line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")]
        if names:
            assert info["cpu_model"] == names[0]
