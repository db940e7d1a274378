"""Candidate regions from clusters of the residual trajectories (torchrig.fit.clusters)."""

import pytest
import torch

from torchrig.fit.clusters import residual_clusters

pytestmark = pytest.mark.numeric


def _two_groups(Q=20, seed=0):
    """60 vertices: 0-19 share one residual trajectory, 20-39 another, 40-59 have none."""
    g = torch.Generator().manual_seed(seed)
    r = torch.zeros(Q, 60, 3, dtype=torch.float64)
    r[:, :20] = torch.randn(Q, 1, 3, generator=g, dtype=torch.float64)
    r[:, 20:40] = 0.5 * torch.randn(Q, 1, 3, generator=g, dtype=torch.float64)
    r[:, :40] += 0.01 * torch.randn(Q, 40, 3, generator=g, dtype=torch.float64)
    return r, (r**2).sum((0, 2))


def test_vertices_that_move_alike_form_one_cluster_each_worst_first():
    r, sse = _two_groups()
    clusters = residual_clusters(r, sse, num_clusters=2, min_size=5, max_size=100)
    assert [sorted(c.tolist()) for c in clusters] == [list(range(20)), list(range(20, 40))]
    again = residual_clusters(r, sse, num_clusters=2, min_size=5, max_size=100)
    assert all(torch.equal(a, b) for a, b in zip(clusters, again, strict=True))  # deterministic


def test_small_clusters_are_dropped_large_ones_capped_and_locked_vertices_left_out():
    r, sse = _two_groups()
    lock = torch.zeros(60, dtype=torch.bool)
    lock[20:40] = True
    clusters = residual_clusters(r, sse, num_clusters=3, min_size=5, max_size=8, lock=lock)
    assert clusters and all(c.numel() <= 8 and bool((c < 20).all()) for c in clusters)  # no locked vertex
    (only,) = residual_clusters(r, sse, num_clusters=1, min_size=5, max_size=8, lock=lock)
    worst = torch.topk(sse[:20], 8).indices
    assert sorted(only.tolist()) == sorted(worst.tolist())  # capped to its worst vertices
    assert residual_clusters(r, sse, num_clusters=2, min_size=25, max_size=100) == []
    assert residual_clusters(r, torch.zeros(60, dtype=torch.float64), 2, 1, 10) == []  # nothing to fix
