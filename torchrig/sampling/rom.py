"""Range of motion: the config (``sampling.rom``, ``sampling.limits``) resolved into per-joint limits.

glTF has no joint limits, so a skinned asset's skeleton comes with the default range of
:class:`~torchrig.skeleton.JointLimits` (swing cone ``pi/2``, twist ``+-pi/2`` for every joint). The
conversion is trained and judged on poses inside the limits (training and held-out poses alike), so
the limits decide what the converted rig is good for. They resolve in this order, each step
overriding the earlier ones for the joints it touches:

1. the source's own limits (a demo's, or the default);
2. a global cone ``sampling.limits.swing`` / ``sampling.limits.twist`` (degrees), when set;
3. ``sampling.rom: clips``: each joint's range in the asset's animation clips (the largest swing
   angle and the twist interval about the joint's twist axis, relative to rest; see
   :func:`clip_ranges`) widened by ``sampling.limits.margin`` degrees;
4. per-joint entries ``sampling.limits.joints`` (joint-name glob patterns, ``fnmatch``), in order.

The swing-twist decomposition is :func:`torchrig.rotations.swing_twist` about the skeleton's twist
axes, exactly what :meth:`JointLimits.contains` tests and what :mod:`torchrig.sampling.grid` samples.
"""

from __future__ import annotations

import fnmatch
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from torch import Tensor

from torchrig.configtools import ConfigError
from torchrig.errors import InputError
from torchrig.rotations import swing_twist
from torchrig.skeleton import JointLimits, Skeleton

__all__ = [
    "JointRom",
    "RomConfig",
    "RomMode",
    "clip_ranges",
    "resolve_limits",
    "limits_table",
    "write_limits",
    "set_rom",
    "record_rom",
    "apply_rom",
]

#: ``sampling.rom``: ``"skeleton"`` (the source's limits, default) or ``"clips"`` (the animation clips' range)
RomMode = Literal["skeleton", "clips"]

#: default margin (degrees) added around the clips' range; chosen by measurement (docs/design.md, "Range of motion")
DEFAULT_MARGIN = 10.0


@dataclass
class JointRom:
    """Limits of the joints whose names match ``name`` (a glob pattern, e.g. ``"*Arm*"``), degrees.

    swing: cone half-angle; twist: symmetric twist ``[-twist, twist]``; twist_min / twist_max: an
    asymmetric twist interval (overrides ``twist``). Unset (null) values keep the earlier step's value.
    """

    name: str = "*"
    swing: float | None = None
    twist: float | None = None
    twist_min: float | None = None
    twist_max: float | None = None

    def validate(self) -> None:
        if self.swing is not None and not 0.0 <= self.swing <= 180.0:
            raise InputError(f"joints[{self.name!r}].swing must be in [0, 180] degrees, got {self.swing}")
        if self.twist is not None and not 0.0 <= self.twist <= 180.0:
            raise InputError(f"joints[{self.name!r}].twist must be in [0, 180] degrees, got {self.twist}")
        lo = -180.0 if self.twist_min is None else self.twist_min
        hi = 180.0 if self.twist_max is None else self.twist_max
        if not -180.0 <= lo <= hi <= 180.0:
            raise InputError(
                f"joints[{self.name!r}]: need -180 <= twist_min <= twist_max <= 180, got {self.twist_min}, "
                f"{self.twist_max}"
            )


@dataclass
class RomConfig:
    """``sampling.limits``: the range of motion in degrees (see the module docstring for the order).

    swing: global swing cone half-angle for every joint (default null: keep the source's).
    twist: global symmetric twist ``[-twist, twist]`` (default null: keep the source's).
    margin: degrees added to each side of the clips' range with ``sampling.rom: clips`` (default 10).
    joints: per-joint limits, a list of ``{name: <glob>, swing, twist, twist_min, twist_max}``.
    """

    swing: float | None = None
    twist: float | None = None
    margin: float = DEFAULT_MARGIN
    joints: list[JointRom] = field(default_factory=list)

    def validate(self) -> None:
        for key in ("swing", "twist"):
            v = getattr(self, key)
            if v is not None and not 0.0 <= v <= 180.0:
                raise InputError(f"limits.{key} must be in [0, 180] degrees, got {v}")
        if not 0.0 <= self.margin <= 180.0:
            raise InputError(f"limits.margin must be in [0, 180] degrees, got {self.margin}")


def clip_ranges(skeleton: Skeleton, clips: dict[str, Tensor]) -> dict[str, Tensor]:
    """How far each joint moves in the clips, relative to rest, about its twist axis (radians).

    Args:
        skeleton: the J joints and their twist axes.
        clips: name -> ``(T, J, 4)`` local rotations.

    Returns:
        ``{"swing": (J,), "twist_min": (J,), "twist_max": (J,)}`` over all frames of all clips (the rest
        pose included, so a joint that never moves has zeros), float64.
    """
    J = skeleton.num_joints
    sk = skeleton.map(lambda t: t.to(torch.float64))
    frames = [sk.rest_pose(1)] + [c.detach().to("cpu", torch.float64).reshape(-1, J, 4) for c in clips.values()]
    rel = sk.relative_rotations(torch.cat(frames))
    sw, tw = swing_twist(rel, sk.limits.twist_axis)
    return {"swing": sw.max(0).values, "twist_min": tw.min(0).values, "twist_max": tw.max(0).values}


def resolve_limits(
    mode: RomMode, rom: RomConfig, skeleton: Skeleton, clips: dict[str, Tensor], where: str = "sampling"
) -> JointLimits:
    """The per-joint limits of the config (module docstring), in the skeleton's dtype.

    Raises:
        ConfigError: ``mode="clips"`` without clips, or a ``joints`` pattern matching no joint.
    """
    lim = skeleton.limits.map(lambda t: t.detach().to("cpu", torch.float64).clone())
    rad = math.pi / 180.0
    if rom.swing is not None:
        lim.swing[:] = rom.swing * rad
    if rom.twist is not None:
        lim.twist_min[:], lim.twist_max[:] = -rom.twist * rad, rom.twist * rad
    if mode == "clips":
        if not clips:
            raise ConfigError(
                f"{where}.rom=clips: the source has no animation clips to take the range of motion from; "
                f"use {where}.rom=skeleton with {where}.limits.swing / twist"
            )
        r, m = clip_ranges(skeleton, clips), rom.margin * rad
        lim.swing = (r["swing"] + m).clamp(max=math.pi)
        lim.twist_min = (r["twist_min"] - m).clamp(min=-math.pi)
        lim.twist_max = (r["twist_max"] + m).clamp(max=math.pi)
    for k, entry in enumerate(rom.joints):
        hits = [j for j, n in enumerate(skeleton.names) if fnmatch.fnmatchcase(n, entry.name)]
        if not hits:
            raise ConfigError(
                f"{where}.limits.joints[{k}].name={entry.name!r} matches no joint; joints are {skeleton.names}"
            )
        for j in hits:
            if entry.swing is not None:
                lim.swing[j] = entry.swing * rad
            if entry.twist is not None:
                lim.twist_min[j], lim.twist_max[j] = -entry.twist * rad, entry.twist * rad
            if entry.twist_min is not None:
                lim.twist_min[j] = entry.twist_min * rad
            if entry.twist_max is not None:
                lim.twist_max[j] = entry.twist_max * rad
    bad = [skeleton.names[j] for j in torch.nonzero(lim.twist_min > lim.twist_max)[:, 0].tolist()]
    if bad:
        raise ConfigError(f"{where}.limits: twist_min > twist_max for joints {bad}")
    return lim.map(lambda t: t.to(skeleton.dtype))


def limits_table(skeleton: Skeleton, limits: JointLimits, clips: dict[str, Tensor], mode: str, rom: RomConfig) -> dict:
    """The content of ``limits.json``: per joint its parent, twist axis, limits and clip range (degrees)."""
    r = clip_ranges(skeleton, clips) if clips else None
    joints = []
    for j, name in enumerate(skeleton.names):
        p = int(skeleton.parents[j])
        row = {
            "name": name,
            "parent": skeleton.names[p] if p >= 0 else None,
            "twist_axis": [round(float(x), 6) for x in limits.twist_axis[j]],
            "swing_deg": _deg(limits.swing[j]),
            "twist_min_deg": _deg(limits.twist_min[j]),
            "twist_max_deg": _deg(limits.twist_max[j]),
        }
        if r is not None:
            row["clip_swing_deg"] = _deg(r["swing"][j])
            row["clip_twist_min_deg"] = _deg(r["twist_min"][j])
            row["clip_twist_max_deg"] = _deg(r["twist_max"][j])
        joints.append(row)
    return {
        "rom": mode,
        "margin_deg": rom.margin if mode == "clips" else None,
        "global_swing_deg": rom.swing,
        "global_twist_deg": rom.twist,
        "clips": sorted(clips),
        "joints": joints,
    }


def _deg(radians: Tensor) -> float:
    """Degrees, rounded to 1e-6 (float32 limits and round-off leave noise like 1e-17 or 9.99999971)."""
    return round(float(radians) * 180.0 / math.pi, 6) + 0.0


def write_limits(path: str | Path, table: dict) -> None:
    """Write ``limits.json`` (see :func:`limits_table`)."""
    Path(path).write_text(json.dumps(table, indent=2, allow_nan=False) + "\n")


def set_rom(cfg_sampling, source) -> dict:
    """Resolve the config's range of motion and set it on ``source.skeleton.limits`` (so training and held-out
    poses follow it); returns its table (:func:`limits_table`). The sample stage's first step.

    ``cfg_sampling`` is the config's ``sampling`` section (fields ``rom`` and ``limits``).
    """
    mode = cfg_sampling.rom
    rom = cfg_sampling.limits
    clips = dict(getattr(source, "animations", {}) or {})
    limits = resolve_limits(mode, rom, source.skeleton, clips)
    source.skeleton.limits = limits.map(lambda t: t.to(source.skeleton.rest_rotations))
    return limits_table(source.skeleton, source.skeleton.limits, clips, mode, rom)


def record_rom(table: dict, work: Path, tb=None) -> None:
    """Write the range of motion ``table`` as ``work/limits.json`` and, with ``tb``, to TensorBoard as text."""
    write_limits(work / "limits.json", table)
    if tb is not None:
        tb.add_text("sampling/limits", _markdown(table), 0)


def apply_rom(cfg_sampling, source, work: Path, tb=None) -> dict:
    """:func:`set_rom`, then :func:`record_rom` into ``work`` (and ``tb``). Returns the table."""
    table = set_rom(cfg_sampling, source)
    record_rom(table, work, tb)
    return table


def _markdown(table: dict) -> str:
    """A Markdown table of the limits (TensorBoard's text plugin renders Markdown)."""
    head = "| joint | parent | swing | twist min | twist max | clip swing | clip twist |\n|---|---|---|---|---|---|---|"
    rows = [f"rom: **{table['rom']}**, margin {table['margin_deg']} deg\n", head]
    for r in table["joints"]:
        clip = (
            f"{r['clip_swing_deg']:.1f} | {r['clip_twist_min_deg']:.1f} .. {r['clip_twist_max_deg']:.1f}"
            if "clip_swing_deg" in r
            else "- | -"
        )
        rows.append(
            f"| {r['name']} | {r['parent'] or '-'} | {r['swing_deg']:.1f} | {r['twist_min_deg']:.1f} | "
            f"{r['twist_max_deg']:.1f} | {clip} |"
        )
    return "\n".join(rows)
