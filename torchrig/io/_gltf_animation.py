"""glTF animations -> poses: keyframe interpolation (STEP / LINEAR / CUBICSPLINE) and clip sampling.

A pose is the local rotation of every skin joint, so only ``rotation`` channels on skin joints
become pose data. ``translation`` / ``scale`` channels on joints are ignored when they hold the
rest value throughout (many exporters write them anyway) and dropped with a warning otherwise;
channels on other nodes are ignored with a warning; ``weights`` (morph-target) animation of the
skinned mesh is refused.

Clip sampling: a clip spans ``[t0, t1]``, the smallest and largest keyframe time of its joint
rotation channels. With ``fps`` set, it is sampled at ``t0 + k / fps`` for ``k = 0, 1, ...`` up to ``t1``,
and ``t1`` itself is appended when it is not on that grid (so the last keyframe is always a
frame). With ``fps=None`` it is sampled at the sorted union of the rotation keyframe times.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Collection, Sequence

import numpy as np
import torch

from torchrig.errors import InputError
from torchrig.gltf.components import BYTE, FLOAT, SHORT, UBYTE, USHORT
from torchrig.gltf.reader import GltfFile, get
from torchrig.rotations import quat_normalize, quat_slerp

__all__ = ["sample_keyframes", "clip_sample_times", "read_clips"]

_INTERPOLATIONS = ("LINEAR", "STEP", "CUBICSPLINE")
#: most samples of one clip (a corrupt keyframe time of 1e30 s would otherwise allocate without end)
MAX_CLIP_FRAMES = 1_000_000


def sample_keyframes(
    key_times: np.ndarray, values: np.ndarray, interpolation: str, t: np.ndarray, rotation: bool
) -> np.ndarray:
    """Evaluate a glTF animation sampler at times ``t``.

    Args:
        key_times: ``(n,)`` strictly increasing keyframe times.
        values: ``(n, C)`` keyframe values, or ``(3n, C)`` for CUBICSPLINE as
            ``(in-tangent a_k, value v_k, out-tangent b_k)`` triplets.
        interpolation: ``"LINEAR"`` (slerp for rotations), ``"STEP"`` or ``"CUBICSPLINE"``.
        t: ``(T,)`` sample times; times outside the keyframe range clamp to the first/last value.
        rotation: the values are quaternions xyzw (slerp for LINEAR, result normalised).

    Returns:
        ``(T, C)`` float64 samples.
    """
    kt = torch.as_tensor(key_times, dtype=torch.float64)
    v = torch.as_tensor(values, dtype=torch.float64)
    tt = torch.as_tensor(t, dtype=torch.float64)
    n, C = kt.shape[0], v.shape[-1]
    if interpolation == "CUBICSPLINE":
        v = v.reshape(n, 3, C)
        a, val, b = v[:, 0], v[:, 1], v[:, 2]
    else:
        val = v
    if n == 1:
        out = val[0].expand(tt.shape[0], C)
    elif interpolation == "STEP":
        k = (torch.searchsorted(kt, tt, right=True) - 1).clamp(0, n - 1)
        out = val[k]
    else:
        k = (torch.searchsorted(kt, tt, right=True) - 1).clamp(0, n - 2)
        td = kt[k + 1] - kt[k]
        s = ((tt - kt[k]) / td).clamp(0.0, 1.0)
        if interpolation == "LINEAR":
            if rotation:
                out = quat_slerp(val[k], val[k + 1], s)
            else:
                out = val[k] + (val[k + 1] - val[k]) * s[:, None]
        else:
            # glTF 2.0 spec, Appendix C (cubic Hermite spline), with s in [0, 1] and td = t_{k+1} - t_k:
            # p(s) = (2s^3 - 3s^2 + 1) v_k + td (s^3 - 2s^2 + s) b_k + (-2s^3 + 3s^2) v_{k+1} + td (s^3 - s^2) a_{k+1}
            s2, s3 = s * s, s * s * s
            h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
            h01, h11 = -2 * s3 + 3 * s2, s3 - s2
            out = (
                h00[:, None] * val[k]
                + (td * h10)[:, None] * b[k]
                + h01[:, None] * val[k + 1]
                + (td * h11)[:, None] * a[k + 1]
            )
    if rotation:
        out = quat_normalize(out)
    return out.numpy().copy()


def clip_sample_times(t0: float, t1: float, fps: float | None, key_times: Sequence[np.ndarray]) -> np.ndarray:
    """Sample times ``(T,)`` of a clip spanning ``[t0, t1]``: a uniform ``fps`` grid plus ``t1``.

    With ``fps=None``: the sorted union of ``key_times`` (each ``(n_i,)``).
    """
    if fps is None:
        return np.unique(np.concatenate([np.asarray(k, dtype=np.float64) for k in key_times]))
    if not (fps > 0 and math.isfinite(fps)):
        raise InputError(f"fps: expected a positive number or None, got {fps}")
    n = int(math.floor((t1 - t0) * fps + 1e-6)) + 1
    times = t0 + np.arange(n, dtype=np.float64) / fps
    if t1 - times[-1] > 1e-6:
        times = np.append(times, t1)
    return times


def _key_times(f: GltfFile, index: int, what: str) -> np.ndarray:
    times = f.accessor(index, f"{what} input", {"SCALAR"}, {FLOAT})[:, 0]
    if times.shape[0] > 1 and not (np.diff(times) > 0).all():
        bad = int(np.nonzero(np.diff(times) <= 0)[0][0])
        raise f.error(f"{what} input: keyframe times must increase strictly, got {times[bad]} then {times[bad + 1]}")
    return times


def _key_values(f: GltfFile, index: int, what: str, path: str, n: int, interpolation: str) -> np.ndarray:
    count = 3 * n if interpolation == "CUBICSPLINE" else n
    if path == "rotation":
        acc = (f.doc.accessors or [])[index] if isinstance(index, int) and 0 <= index < len(f.doc.accessors) else None
        if get(acc, "componentType") not in (None, FLOAT) and not get(acc, "normalized", False):
            raise f.error(f"{what} output (accessor {index}): integer rotations must be normalized")
        values = f.accessor(
            index, f"{what} output", {"VEC4"}, {FLOAT, BYTE, UBYTE, SHORT, USHORT}, count=count, normalize=True
        )
        keys = values if interpolation != "CUBICSPLINE" else values.reshape(n, 3, 4)[:, 1]
        norms = np.linalg.norm(keys, axis=-1)
        if (norms < 1e-6).any():
            raise f.error(f"{what} output: zero-length rotation quaternion at keyframe {int(np.argmin(norms))}")
        return values
    return f.accessor(index, f"{what} output", {"VEC3"}, {FLOAT}, count=count)


def read_clips(
    f: GltfFile,
    joint_nodes: Sequence[int],
    joint_names: Sequence[str],
    rest_rotations: np.ndarray,
    rest_translations: np.ndarray,
    rest_scales: np.ndarray,
    mesh_nodes: Collection[int],
    fps: float | None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """All animation clips sampled to poses.

    Args:
        f: the opened file.
        joint_nodes: ``J`` node indices of the skeleton joints (skeleton order).
        joint_names: ``J`` joint names, for messages.
        rest_rotations, rest_translations, rest_scales: ``(J, 4)``, ``(J, 3)``, ``(J, 3)`` rest TRS.
        mesh_nodes: nodes that instantiate the skinned mesh (``weights`` animation on them is refused).
        fps: sampling rate, or None for the keyframe times (see the module docstring).

    Returns:
        ``(poses, times)``: clip name -> ``(T, J, 4)`` local rotations and clip name -> ``(T,)`` seconds.
    """
    joint_of = {node: j for j, node in enumerate(joint_nodes)}
    nodes = f.doc.nodes or []
    scale_t = max(float(np.linalg.norm(rest_translations, axis=-1).max(initial=0.0)), 1e-6)
    poses: dict[str, np.ndarray] = {}
    times_out: dict[str, np.ndarray] = {}
    for ai, anim in enumerate(f.doc.animations or []):
        clip = get(anim, "name") or f"animation_{ai}"
        if clip in poses:
            clip = f"{clip}_{ai}"
        samplers = get(anim, "samplers", [])
        rot: dict[int, tuple[np.ndarray, np.ndarray, str]] = {}
        other: list[tuple[int, str, np.ndarray, np.ndarray, str]] = []
        seen: set[tuple[int, str]] = set()
        for ci, ch in enumerate(get(anim, "channels", [])):
            target = get(ch, "target")
            node, path = get(target, "node"), get(target, "path")
            what = f"animation {clip!r} channel {ci}"
            if node is None:
                warnings.warn(f"{f.path}: {what} ({path}) targets no node; ignored", stacklevel=3)
                continue
            if not isinstance(node, int) or not 0 <= node < len(nodes):
                raise f.error(f"{what}: target node {node!r} does not exist")
            node_name = get(nodes[node], "name") or f"node {node}"
            if path == "weights":
                if node in mesh_nodes:
                    raise f.error(
                        f"{what}: morph-target (weights) animation of the skinned mesh node {node_name!r} "
                        "is not supported (poses are joint rotations only)"
                    )
                warnings.warn(f"{f.path}: {what}: morph-target animation of {node_name!r} ignored", stacklevel=3)
                continue
            if path not in ("rotation", "translation", "scale"):
                warnings.warn(f"{f.path}: {what}: unsupported path {path!r} ignored", stacklevel=3)
                continue
            if node not in joint_of:
                warnings.warn(
                    f"{f.path}: {what}: {path} of {node_name!r}, which is not a skin joint, ignored "
                    "(only joint rotations are poses)",
                    stacklevel=3,
                )
                continue
            if (node, path) in seen:
                raise f.error(f"{what}: a second channel animates the {path} of {node_name!r}")
            seen.add((node, path))
            si = get(ch, "sampler")
            if not isinstance(si, int) or not 0 <= si < len(samplers):
                raise f.error(f"{what}: sampler {si!r} does not exist ({len(samplers)} samplers)")
            interp = get(samplers[si], "interpolation", "LINEAR")
            if interp not in _INTERPOLATIONS:
                raise f.error(f"{what}: interpolation {interp!r}, expected one of {_INTERPOLATIONS}")
            kt = _key_times(f, get(samplers[si], "input"), what)
            kv = _key_values(f, get(samplers[si], "output"), what, path, kt.shape[0], interp)
            if path == "rotation":
                rot[joint_of[node]] = (kt, kv, interp)
            else:
                other.append((joint_of[node], path, kt, kv, interp))
        if not rot:
            if other:
                warnings.warn(f"{f.path}: animation {clip!r} has no joint rotation channel; skipped", stacklevel=3)
            continue
        for j, path, kt, kv, interp in other:
            keys = kv if interp != "CUBICSPLINE" else kv.reshape(kt.shape[0], 3, 3)[:, 1]
            rest = rest_translations[j] if path == "translation" else rest_scales[j]
            dev = float(np.abs(keys - rest).max())
            if interp == "CUBICSPLINE":
                tangents = kv.reshape(kt.shape[0], 3, 3)[:, [0, 2]]
                dev = max(dev, float(np.abs(tangents).max()) * float(kt[-1] - kt[0]))
            tol = 1e-4 * (scale_t if path == "translation" else 1.0)
            if dev > tol:
                warnings.warn(
                    f"{f.path}: animation {clip!r}: the {path} channel of joint {joint_names[j]!r} "
                    f"(node {joint_nodes[j]}) moves it away from its rest {path} (max deviation {dev:.3g}); "
                    "poses hold local rotations only, so this channel is dropped",
                    stacklevel=3,
                )
        all_times = [kt for kt, _, _ in rot.values()]
        t0 = min(float(kt[0]) for kt in all_times)
        t1 = max(float(kt[-1]) for kt in all_times)
        if fps is not None and (t1 - t0) * fps > MAX_CLIP_FRAMES:
            raise f.error(
                f"animation {clip!r} spans {t1 - t0:.6g} s: at fps={fps:g} that is more than {MAX_CLIP_FRAMES} frames"
            )
        t = clip_sample_times(t0, t1, fps, all_times)
        clip_poses = np.broadcast_to(rest_rotations, (t.shape[0],) + rest_rotations.shape).copy()
        for j, (kt, kv, interp) in rot.items():
            clip_poses[:, j] = sample_keyframes(kt, kv, interp, t, rotation=True)
        poses[clip] = clip_poses
        times_out[clip] = t
    return poses, times_out
