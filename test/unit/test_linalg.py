"""The small batched linear-algebra kernels of the core (mstrack_node.core.linalg)."""

import numpy as np

from mstrack_node.core.linalg import planar_norm


def test_planar_norm_is_the_summed_squares_bit_for_bit():
    """The fast form gives the same bits as the reduction it replaced, and the length
    np.linalg.norm gives to rounding, over a batch of shapes and magnitudes."""
    rng = np.random.default_rng(3)
    for shape in ((7, 2), (4, 5, 2), (3, 6, 6, 2)):
        v = rng.normal(size=shape) * np.exp(rng.uniform(-8.0, 8.0, shape[:-1]))[..., None]
        got = planar_norm(v)
        assert got.shape == shape[:-1]
        assert np.array_equal(got, np.sqrt((v**2).sum(axis=-1)))
        np.testing.assert_allclose(got, np.linalg.norm(v, axis=-1), rtol=1e-15)
    assert planar_norm(np.array([3.0, 4.0])) == 5.0
