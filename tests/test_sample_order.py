"""The blue-noise sampler's particle order: a Morton (Z-order) curve, so that particles near in
space get near indices (what the membership loops' caches need)."""

from __future__ import annotations

import numpy as np

from opsim.geometry import blue_noise, primitives
from opsim.geometry.sampling import curve_order


def _morton_key(c) -> int:
    """Reference Z-order key: the bits of (x, y, z) interleaved, x lowest, one bit at a time."""
    key = 0
    for b in range(21):
        for d in range(3):
            key |= ((int(c[d]) >> b) & 1) << (3 * b + d)
    return key


def test_curve_order_visits_the_octants_of_a_lattice_in_z_order():
    rng = np.random.default_rng(1)
    cells = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = (cells[rng.permutation(len(cells))] + 0.5) * 0.1  # cell centres, shuffled
    o = curve_order(pts, 0.1)
    assert sorted(o) == list(range(len(pts)))  # a permutation
    keys = [_morton_key(np.floor(p / 0.1)) for p in pts[o]]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    # The first 8 are the 2x2x2 corner block; every aligned 2x2x2 block is contiguous.
    blocks = np.floor(pts[o] / 0.2).astype(int)
    assert np.all(blocks[:8] == 0)
    for s in range(0, len(pts), 8):
        assert len({tuple(b) for b in blocks[s : s + 8]}) == 1
    assert len(curve_order(np.zeros((0, 3)), 0.1)) == 0


def test_blue_noise_neighbours_get_near_indices():
    h = 0.05
    s = blue_noise(primitives.sphere(0.25), h, seed=0)
    from scipy.spatial import cKDTree

    pairs = cKDTree(s.positions).query_pairs(1.75 * h, output_type="ndarray")
    gap = np.abs(pairs[:, 0] - pairs[:, 1])
    # In random order the median index gap of neighbours would be about n/3.4 (|U - U'| of two
    # uniform indices has median (1 - 1/sqrt 2) n); along the curve it stays a few layers.
    assert np.median(gap) < 0.1 * s.n, (np.median(gap), s.n)
