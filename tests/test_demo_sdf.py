"""Implicit shapes and marching tetrahedra (torchrig.demo_sdf)."""

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from torchrig.demo_sdf import marching_tetrahedra, sdf_capsule, sdf_ellipsoid, smooth_min, smooth_union


def _grid(lo: float, hi: float, h: float):
    g = np.stack(np.meshgrid(*[np.arange(lo, hi + 1e-9, h)] * 3, indexing="ij"), -1)
    return g, g.reshape(-1, 3)


def _edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return d, np.unique(np.sort(d, 1), axis=0, return_counts=True)[1]


def test_sphere_is_closed_welded_outward_and_accurate():
    h, r = 0.1, 0.8
    g, p = _grid(-1.1, 1.1, h)
    v, f = marching_tetrahedra((np.linalg.norm(p, axis=1) - r).reshape(g.shape[:3]), g[0, 0, 0], h)
    directed, counts = _edges(f)
    assert (counts == 2).all()  # every edge shared by exactly two faces
    assert len(np.unique(directed, axis=0)) == len(directed)  # consistently oriented
    assert len(v) - len(counts) + len(f) == 2  # genus 0, one component
    assert cKDTree(v).query(v, k=2)[0][:, 1].min() > 0.02 * h  # welded: no duplicated positions
    volume = (v[f[:, 0]] * np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert volume == pytest.approx(4 / 3 * math.pi * r**3, rel=0.03)  # positive: faces point outwards
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), r, atol=0.15 * h)


def test_primitives_and_smooth_union():
    p = np.array([[0.0, 0, 0], [0.0, 2.0, 0], [3.0, 0, 0]])
    np.testing.assert_allclose(sdf_capsule(p, [0, 0, 0], [0, 1, 0], 0.5, 0.5), [-0.5, 0.5, math.hypot(3, 0) - 0.5])
    np.testing.assert_allclose(sdf_ellipsoid(p, [0, 0, 0], [1, 2, 1]), [-1.0, 0.0, 2.0])
    a, b = np.array([0.0, 1.0, -1.0]), np.array([0.0, 5.0, 5.0])
    np.testing.assert_allclose(smooth_min(a, b, 0.5), [-0.125, 1.0, -1.0])  # blends only where |a - b| < k
    assert (smooth_union([a, b, a + 1], 0.5) <= np.minimum(a, b)).all()


def test_surface_touching_the_boundary_is_refused():
    g, p = _grid(-1.0, 1.0, 0.25)
    with pytest.raises(ValueError, match="boundary"):
        marching_tetrahedra((np.linalg.norm(p, axis=1) - 1.5).reshape(g.shape[:3]), g[0, 0, 0], 0.25)
