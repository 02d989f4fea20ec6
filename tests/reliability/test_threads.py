"""hmc results are bit-identical for any torch thread count (fixed-order sums over vertices)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from corpus import good  # noqa: E402


@pytest.mark.slow
def test_hmc_points_identical_for_1_and_3_threads(tmp_path):
    import hmc_usd

    # Big enough (1,600 source vertices) for torch to split the sums over vertices between threads.
    s, _, _ = good(tmp_path, "multi", n_frames=4, n_sides=40, n_rings=40)
    n0 = torch.get_num_threads()
    points = []
    try:
        for n in (1, 3):
            torch.set_num_threads(n)
            result = hmc_usd.retarget(s, target="/World/Target")
            points.append(result.frame_points(0, len(result.times)))
            assert torch.get_num_threads() == n  # fixed_order restores the caller's count
    finally:
        torch.set_num_threads(n0)
    assert np.array_equal(points[0], points[1]), np.abs(points[0] - points[1]).max()
