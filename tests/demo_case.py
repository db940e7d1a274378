"""A built-in demo rig with random poses and its own deformation of them, shared by the fit tests."""

from __future__ import annotations

import torch

from torchrig import demos
from torchrig.rotations import axis_angle_to_quat


def demo_case(name: str, Q: int = 50, angle: float = 0.9, seed: int = 0, dtype: torch.dtype = torch.float64):
    """``(source, poses (Q, J, 4), vertices (Q, V, 3))``: demo ``name`` in ``Q`` poses, each joint turned by up to
    ``angle`` radians about a random axis from its rest."""
    src = demos.make_demo(name, dtype=dtype)
    J = src.num_joints
    g = torch.Generator().manual_seed(seed)
    axes = torch.randn(Q, J, 3, generator=g, dtype=dtype)
    rel = axis_angle_to_quat(axes, angle * torch.rand(Q, J, generator=g, dtype=dtype))
    P = src.skeleton.from_relative(rel)
    return src, P, src.deform(P)
