"""torchrig.demo_meshes: the procedural meshes are closed, outward and of the right size; weights; volume."""

import math
from collections import Counter

import numpy as np
import pytest
import torch

from torchrig.demo_meshes import closed_mesh_volume, merge, segment_distances, segment_weights, tube, y_tube


def _closed_and_consistent(v, f):
    """Every directed edge once and its reverse once (closed, consistently oriented), no bad index."""
    assert f.dtype == np.int64 and f.min() >= 0 and f.max() < len(v)
    directed = Counter((int(a), int(b)) for tri in f for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])))
    assert max(directed.values()) == 1
    assert all((b, a) in directed for a, b in directed)
    return len(directed) // 2  # edges


def _volume(v, f):
    return float(closed_mesh_volume(torch.from_numpy(v), torch.from_numpy(f)))


def test_a_straight_tube_is_a_closed_outward_capsule():
    L, r, n, caps = 2.0, 0.3, 64, 6
    x = np.linspace(0, L, 9)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), r, sections=n, caps=caps)
    assert v.shape == (9 * n + 2 * caps * n + 2, 3) and v.dtype == np.float64
    E = _closed_and_consistent(v, f)
    assert len(v) - E + len(f) == 2  # a sphere's Euler characteristic
    polygon = n / (2 * math.pi) * math.sin(2 * math.pi / n)  # area of a regular n-gon / circle
    capsule = polygon * (math.pi * r * r * L + 4 / 3 * math.pi * r**3)
    assert _volume(v, f) == pytest.approx(capsule, rel=0.03)  # positive: the faces point outwards
    radial = np.linalg.norm(v[:, 1:], axis=1)
    assert (
        radial.max() == pytest.approx(r)
        and v[:, 0].min() == pytest.approx(-r)
        and v[:, 0].max() == pytest.approx(L + r)
    )


def test_a_bent_tube_with_varying_radii_and_a_fixed_normal():
    t = np.linspace(0, math.pi / 2, 12)
    path = np.stack([np.cos(t), np.sin(t), 0 * t], 1)
    v, f = tube(path, np.linspace(0.1, 0.2, 12), sections=12, caps=2, normal=np.array([0.0, 0.0, 1.0]))
    _closed_and_consistent(v, f)
    assert _volume(v, f) > 0
    first_ring = v[1 + 2 * 12 : 1 + 3 * 12]  # after the pole and the 2 cap rings: the ring at path[0]
    np.testing.assert_allclose(first_ring[0], path[0] + [0, 0, 0.1], atol=1e-12)  # vertex 0 along the normal
    with pytest.raises(ValueError, match=r"tube: path must have shape \(R >= 2, 3\), got \(1, 3\)"):
        tube(path[:1], 0.1)


def test_the_y_tube_is_one_closed_outward_surface():
    v, f, starts = y_tube(sections=12, seam=3, trunk_rings=6, branch_rings=8)
    E = _closed_and_consistent(v, f)
    assert len(v) - E + len(f) == 2
    assert _volume(v, f) > 0
    assert starts.shape == (2, 3) and starts[0, 0] > 0 > starts[1, 0]
    assert v[:, 1].min() == pytest.approx(-0.2)  # the trunk's pole
    with pytest.raises(ValueError, match="sections must be even and seam >= 2"):
        y_tube(sections=11)
    with pytest.raises(ValueError, match="sections must be even and seam >= 2"):
        y_tube(seam=1)


def test_merge_reindexes_and_volumes_add():
    a = tube(np.array([[0.0, 0, 0], [1, 0, 0]]), 0.2, sections=8, caps=2)
    b = tube(np.array([[0.0, 3, 0], [0, 4, 0]]), 0.1, sections=6, caps=1)
    v, f = merge([a, b])
    assert len(v) == len(a[0]) + len(b[0]) and np.array_equal(f[: len(a[1])], a[1])
    assert np.array_equal(f[len(a[1]) :], b[1] + len(a[0]))
    _closed_and_consistent(v, f)
    assert _volume(v, f) == pytest.approx(_volume(*a) + _volume(*b), rel=1e-12)


def test_segment_distances_against_brute_force_sampling():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 3))
    s, e = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    e[2] = s[2]  # a degenerate segment: the distance to its point
    d = segment_distances(p, s, e)
    t = np.linspace(0, 1, 20001)
    for b in range(3):
        pts = s[b] + t[:, None] * (e[b] - s[b])
        brute = np.linalg.norm(p[:, None] - pts[None], axis=-1).min(1)
        np.testing.assert_allclose(d[:, b], brute, atol=1e-4)
    np.testing.assert_allclose(d[:, 2], np.linalg.norm(p - s[2], axis=1))


def test_segment_weights_are_sparse_normalised_and_follow_the_nearest_bone():
    x = np.linspace(-0.2, 3.2, 60)
    v = np.stack([x, 0.1 * np.ones_like(x), 0 * x], 1)
    starts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    idx, val = segment_weights(v, starts, starts + [1.0, 0, 0], sigma=0.05, max_influences=2)
    assert idx.shape == val.shape and idx.shape[1] <= 2 and idx.dtype == np.int64
    np.testing.assert_allclose(val.sum(1), 1.0, atol=1e-12)
    assert (val >= 0).all()
    nearest = np.clip(np.floor(x), 0, 2).astype(int)
    centre = np.abs(x - np.floor(x) - 0.5) < 0.3  # well inside a bone
    assert (idx[centre, np.argmax(val[centre], 1)] == nearest[centre]).all()
    allowed = np.ones((60, 3), dtype=bool)
    allowed[:, 1] = False
    idx2, val2 = segment_weights(v, starts, starts + [1.0, 0, 0], sigma=0.05, allowed=allowed)
    assert not ((idx2 == 1) & (val2 > 0)).any()


def test_closed_mesh_volume_of_a_cube_batched_and_its_gradient():
    corners = torch.tensor([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=torch.float64)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]  # outward
    faces = torch.tensor([t for a, b, c, d in quads for t in ([a, b, c], [a, c, d])])
    assert float(closed_mesh_volume(corners, faces)) == pytest.approx(1.0)
    batch = torch.stack([corners, 2 * corners + 5.0, corners * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)])
    torch.testing.assert_close(closed_mesh_volume(batch, faces), torch.tensor([1.0, 8.0, 6.0], dtype=torch.float64))
    assert float(closed_mesh_volume(corners, faces.flip(1))) == pytest.approx(-1.0)  # inward faces: negative
    x = corners + 0.1 * torch.randn(8, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: closed_mesh_volume(p, faces), (x.requires_grad_(True),))
