"""Range of motion: config keys, resolution order, clip ranges, limits.json, TensorBoard text, sampled poses."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from torchrig.config import ConfigError, load_config
from torchrig.io.gltf import load_gltf
from torchrig.rotations import quat_multiply, swing_twist
from torchrig.sampling import random_poses, select_poses
from torchrig.sampling.rom import JointRom, RomConfig, apply_rom, clip_ranges, resolve_limits
from torchrig.skeleton import Skeleton

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

ROOT = Path(__file__).resolve().parents[1].parent
RIGGED = ROOT / "tests" / "assets" / "RiggedSimple.glb"
DEG = math.pi / 180


def _chain() -> Skeleton:
    """Three joints along +x, identity rest rotations: twist axis +x for every joint."""
    t = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]], dtype=torch.float64)
    return Skeleton(["hip", "arm_L", "arm_R"], [-1, 0, 1], t, torch.tensor([[0.0, 0, 0, 1]] * 3, dtype=torch.float64))


def _axis_angle(axis, deg: float) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    h = deg * DEG / 2
    return torch.cat([a * math.sin(h), torch.tensor([math.cos(h)], dtype=torch.float64)])


def _clip(T: int = 9) -> torch.Tensor:
    """Joint 1 swings up to 25 deg about z and twists -5 .. 40 deg about x; joints 0 and 2 stay at rest."""
    clip = torch.zeros(T, 3, 4, dtype=torch.float64)
    clip[..., 3] = 1
    for k, s in enumerate(torch.linspace(0, 1, T).tolist()):
        swing, twist = _axis_angle([0, 0, 1], 25 * s), _axis_angle([1, 0, 0], -5 + 45 * s)
        clip[k, 1] = quat_multiply(swing, twist)
    return clip


def test_skeleton_mode_keeps_the_source_limits():
    sk = _chain()
    lim = resolve_limits("skeleton", RomConfig(), sk, {})
    for k in ("swing", "twist_min", "twist_max", "twist_axis"):
        assert torch.equal(getattr(lim, k), getattr(sk.limits, k)), k


def test_global_cone_then_per_joint_globs_in_order():
    rom = RomConfig(
        swing=30,
        twist=20,
        joints=[JointRom(name="arm_*", swing=60), JointRom(name="arm_R", twist_min=-5, twist_max=70)],
    )
    lim = resolve_limits("skeleton", rom, _chain(), {})
    assert torch.allclose(lim.swing, torch.tensor([30.0, 60, 60], dtype=torch.float64) * DEG)
    assert torch.allclose(lim.twist_min, torch.tensor([-20.0, -20, -5], dtype=torch.float64) * DEG)
    assert torch.allclose(lim.twist_max, torch.tensor([20.0, 20, 70], dtype=torch.float64) * DEG)


def test_clip_ranges_and_clips_mode_with_margin():
    sk, clip = _chain(), _clip()
    r = clip_ranges(sk, {"walk": clip})
    # the clip's extremes, relative to rest, about the twist axis (rest pose included: joint 0 and 2 are 0)
    assert torch.allclose(r["swing"], torch.tensor([0.0, 25, 0], dtype=torch.float64) * DEG, atol=1e-9)
    assert torch.allclose(r["twist_min"], torch.tensor([0.0, -5, 0], dtype=torch.float64) * DEG, atol=1e-9)
    assert torch.allclose(r["twist_max"], torch.tensor([0.0, 40, 0], dtype=torch.float64) * DEG, atol=1e-9)
    lim = resolve_limits("clips", RomConfig(margin=10, swing=90), sk, {"walk": clip})  # clips override the cone
    assert torch.allclose(lim.swing, torch.tensor([10.0, 35, 10], dtype=torch.float64) * DEG, atol=1e-9)
    assert torch.allclose(lim.twist_min, torch.tensor([-10.0, -15, -10], dtype=torch.float64) * DEG, atol=1e-9)
    assert torch.allclose(lim.twist_max, torch.tensor([10.0, 50, 10], dtype=torch.float64) * DEG, atol=1e-9)
    # every clip frame is inside; samples drawn in these limits stay within clip range + margin
    assert bool(lim.contains(sk.relative_rotations(clip)).all())
    sk.limits = lim
    sw, tw = swing_twist(sk.relative_rotations(random_poses(sk, 200, seed=3)), sk.limits.twist_axis)
    assert float(sw[:, 1].max()) <= 35 * DEG + 1e-6 and float(sw[:, 1].max()) > 25 * DEG
    assert float(tw[:, 1].min()) >= -15 * DEG - 1e-6 and float(tw[:, 1].max()) <= 50 * DEG + 1e-6


def test_clip_range_is_capped_at_180_degrees():
    sk = _chain()
    clip = _clip()
    clip[:, 2] = _axis_angle([0, 1, 0], 175)
    lim = resolve_limits("clips", RomConfig(margin=30), sk, {"c": clip})
    assert float(lim.swing[2]) == pytest.approx(math.pi)


def test_errors_name_the_key():
    sk = _chain()
    with pytest.raises(ConfigError, match="rom=clips.*no animation clips"):
        resolve_limits("clips", RomConfig(), sk, {})
    with pytest.raises(ConfigError, match=r"joints\[0\].name='leg\*' matches no joint.*hip"):
        resolve_limits("skeleton", RomConfig(joints=[JointRom(name="leg*", swing=10)]), sk, {})
    with pytest.raises(ConfigError, match="twist_min > twist_max.*arm_L"):
        resolve_limits("skeleton", RomConfig(twist=20, joints=[JointRom(name="arm_L", twist_min=30)]), sk, {})


def test_config_keys_parse_and_are_checked():
    cfg = load_config(
        None,
        ["sampling.rom=clips", "sampling.limits.margin=15", "sampling.limits.swing=45",
         'sampling.limits.joints=[{name: "*Arm*", swing: 90, twist_min: -10, twist_max: 30}]'],
    )  # fmt: skip
    assert cfg.sampling.rom == "clips" and cfg.sampling.limits.margin == 15.0 and cfg.sampling.limits.swing == 45.0
    assert cfg.sampling.limits.joints == [JointRom(name="*Arm*", swing=90.0, twist_min=-10.0, twist_max=30.0)]
    assert load_config(None, []).sampling.rom == "skeleton"
    with pytest.raises(ConfigError, match="sampling.rom"):
        load_config(None, ["sampling.rom=animations"])
    with pytest.raises(ConfigError, match=r"limits.swing must be in \[0, 180\]"):
        load_config(None, ["sampling.limits.swing=200"])
    with pytest.raises(ConfigError, match="unknown key 'sampling.limits.joints\\[0\\].swng'"):
        load_config(None, ['sampling.limits.joints=[{name: "a", swng: 3}]'])


class _TB:
    def __init__(self):
        self.texts = {}

    def add_text(self, tag, text, step):
        self.texts[tag] = text


def test_apply_rom_on_an_asset_records_limits_and_sampling_follows(tmp_path):
    """RiggedSimple with rom=clips: limits.json and TensorBoard hold the limits, and both the two-step training
    poses and the held-out poses stay inside the clip range + margin."""
    src = load_gltf(RIGGED, "lbs", dtype=torch.float64)
    cfg = load_config(None, ["sampling.rom=clips", "sampling.limits.margin=5"])
    tb = _TB()
    table = apply_rom(cfg.sampling, src, tmp_path, tb)
    saved = json.loads((tmp_path / "limits.json").read_text())
    assert saved == table and saved["rom"] == "clips" and saved["margin_deg"] == 5.0
    by_name = {r["name"]: r for r in saved["joints"]}
    assert by_name["Bone.001"]["parent"] == "Bone"
    assert by_name["Bone.001"]["clip_swing_deg"] == pytest.approx(34.4, abs=0.1)  # what `torchrig inspect` shows
    assert by_name["Bone.001"]["swing_deg"] == pytest.approx(by_name["Bone.001"]["clip_swing_deg"] + 5)
    assert by_name["Bone"]["swing_deg"] == pytest.approx(5.0)  # the root does not move in the clip
    assert "Bone.001" in tb.texts["sampling/limits"] and "clips" in tb.texts["sampling/limits"]
    sw_lim = torch.tensor([r["swing_deg"] for r in saved["joints"]], dtype=torch.float64) * DEG
    train = select_poses(src, 30, seed=0, n_per_joint=6).poses
    test = random_poses(src.skeleton, 50, seed=1)
    for poses in (train, test):
        sw, _ = swing_twist(src.skeleton.relative_rotations(poses), src.skeleton.limits.twist_axis)
        assert bool((sw <= sw_lim + 1e-6).all())
    assert float(sw[:, 1].max()) > 30 * DEG  # and they use that range
