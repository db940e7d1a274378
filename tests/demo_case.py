"""A built-in demo rig with random poses and its own deformation of them, and a fit interrupted and resumed, shared by
the fit tests."""

from __future__ import annotations

import io
from dataclasses import replace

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


def resumed_fit(cfg, stop: int, source, poses, vertices):
    """The fit of ``cfg`` interrupted after ``stop`` rounds, its ``state_dict`` saved and loaded back with
    ``weights_only=True`` (plain tensors / ints / lists / dicts only), and resumed to its end."""
    from torchrig.fit import SSDSFitter

    part = SSDSFitter(replace(cfg, max_rounds=stop)).fit(source, poses, vertices)
    buf = io.BytesIO()
    torch.save(part.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    return SSDSFitter(cfg).fit(source, poses, vertices, resume_state=state)
