"""torchrig.report.plots: safe names, per-frame errors, and that both plots write a PNG."""

import math

import numpy as np
import pytest
import torch

from torchrig.report.plots import frame_errors, plot_clip_errors, plot_rom, safe_name

PNG = b"\x89PNG\r\n\x1a\n"


def test_safe_name():
    assert safe_name("clip:Walk 1") == "Walk_1"
    assert safe_name("poses:a.b-c_d") == "a.b-c_d"
    assert safe_name("clip:") == "clip" and safe_name("") == "clip"
    assert safe_name("test") == "test" and safe_name("clip:a:b") == "a_b"  # only the first prefix goes
    assert safe_name("clip:../../etc") == ".._.._etc"  # no path separator survives


def test_frame_errors_of_torch_inputs_and_invariances():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(4, 6, 3, generator=g, dtype=torch.float64)
    p = y + 0.01 * torch.randn(4, 6, 3, generator=g, dtype=torch.float64)
    c = frame_errors(p, y, 2.0)
    assert len(c["rmse_pct"]) == len(c["max_pct"]) == 4
    assert all(m >= r for r, m in zip(c["rmse_pct"], c["max_pct"], strict=True))
    e = (p - y).norm(dim=-1).numpy() * 50.0
    np.testing.assert_allclose(c["rmse_pct"], np.sqrt((e**2).mean(1)))
    np.testing.assert_allclose(frame_errors(2 * p, 2 * y, 4.0)["max_pct"], c["max_pct"])  # unit-free


def test_plot_clip_errors_writes_a_png(tmp_path):
    curves = {"converted": {"rmse_pct": [0.1, 0.2, 0.15], "max_pct": [0.3, 0.5, 0.4]},
              "LBS-only": {"rmse_pct": [0.4, 0.5, 0.45], "max_pct": [1.0, 1.2, 1.1]}}  # fmt: skip
    plot_clip_errors(tmp_path / "c.png", "walk", 30.0, curves)
    assert (tmp_path / "c.png").read_bytes()[:8] == PNG


@pytest.mark.parametrize("with_clips", [False, True])
def test_plot_rom_writes_a_png_with_or_without_clip_ranges(tmp_path, with_clips):
    joints = [{"name": f"j{k}", "parent": None, "swing_deg": 60.0, "twist_min_deg": -30.0, "twist_max_deg": 30.0}
              for k in range(3)]  # fmt: skip
    if with_clips:
        for r in joints:
            r.update(clip_swing_deg=20.0, clip_twist_min_deg=-5.0, clip_twist_max_deg=10.0)
    limits = {
        "rom": "clips" if with_clips else "skeleton",
        "margin_deg": 10.0 if with_clips else None,
        "joints": joints,
    }
    sampled = {"swing": np.full(3, math.radians(50)), "twist_min": np.full(3, -0.4), "twist_max": np.full(3, 0.4)}
    plot_rom(tmp_path / "rom.png", limits, sampled)
    assert (tmp_path / "rom.png").read_bytes()[:8] == PNG
