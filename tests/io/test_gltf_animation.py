"""torchrig.io._gltf_animation: keyframe interpolation against closed forms, clip sample times, channel checks."""

import base64
import json
import math
import warnings

import numpy as np
import pytest
import torch

from torchrig.gltf.reader import GltfError, GltfFile
from torchrig.io._gltf_animation import MAX_CLIP_FRAMES, clip_sample_times, read_clips, sample_keyframes
from torchrig.rotations import axis_angle_to_quat, quat_slerp


def test_step_holds_each_key_and_clamps_outside():
    kt = np.array([0.0, 1.0, 2.0])
    v = np.array([[1.0], [2.0], [3.0]])
    out = sample_keyframes(kt, v, "STEP", np.array([-1.0, 0.0, 0.5, 0.999, 1.0, 1.5, 2.0, 5.0]), rotation=False)
    assert out[:, 0].tolist() == [1, 1, 1, 1, 2, 2, 3, 3]


def test_linear_interpolates_vectors_and_slerps_rotations():
    kt = np.array([0.0, 2.0, 3.0])
    v = np.array([[0.0, 0, 0], [2.0, 4, -2], [2.0, 4, 0]])
    out = sample_keyframes(kt, v, "LINEAR", np.array([-1.0, 0.5, 2.0, 2.5, 9.0]), rotation=False)
    np.testing.assert_allclose(out, [[0, 0, 0], [0.5, 1, -0.5], [2, 4, -2], [2, 4, -1], [2, 4, 0]])
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    q = axis_angle_to_quat(axis.expand(2, 3), torch.tensor([0.0, 2.0], dtype=torch.float64))
    got = sample_keyframes(np.array([0.0, 1.0]), q.numpy(), "LINEAR", np.array([0.25, 0.5]), rotation=True)
    expected = axis_angle_to_quat(axis.expand(2, 3), torch.tensor([0.5, 1.0], dtype=torch.float64))  # constant speed
    np.testing.assert_allclose(got, expected.numpy(), atol=1e-12)
    ref = quat_slerp(q[0].expand(2, 4), q[1].expand(2, 4), torch.tensor([0.25, 0.5], dtype=torch.float64))
    np.testing.assert_allclose(got, ref.numpy(), atol=1e-12)


def test_linear_rotations_take_the_shortest_arc_across_the_sign_flip():
    """Keys q and -q' (the same rotations as q, q'): the samples are those of the short arc from q to q'."""
    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand(2, 3)
    q = axis_angle_to_quat(axis, torch.tensor([0.1, 0.5], dtype=torch.float64)).numpy()
    flipped = q.copy()
    flipped[1] *= -1
    t = np.array([0.0, 0.25, 0.5, 1.0])
    a = sample_keyframes(np.array([0.0, 1.0]), q, "LINEAR", t, rotation=True)
    b = sample_keyframes(np.array([0.0, 1.0]), flipped, "LINEAR", t, rotation=True)
    np.testing.assert_allclose(np.abs((a * b).sum(1)), 1.0, atol=1e-12)  # the same rotations
    angles = 2 * np.arctan2(np.linalg.norm(a[:, :3], axis=1), a[:, 3])
    np.testing.assert_allclose(angles, [0.1, 0.2, 0.3, 0.5], atol=1e-12)


def test_cubic_spline_reproduces_a_cubic_with_its_derivative_as_tangents():
    """The Hermite spline through p(t_k) with tangents p'(t_k) of a cubic p is p itself (spec Appendix C)."""
    kt = np.array([0.0, 0.5, 2.0, 2.25])

    def p(t):
        return np.stack([t**3 - 2 * t + 1, -0.5 * t**3 + t**2], -1)

    def dp(t):
        return np.stack([3 * t**2 - 2, -1.5 * t**2 + 2 * t], -1)

    values = np.stack([dp(kt), p(kt), dp(kt)], 1).reshape(-1, 2)  # (in-tangent, value, out-tangent) per key
    t = np.linspace(0.0, 2.25, 37)
    np.testing.assert_allclose(sample_keyframes(kt, values, "CUBICSPLINE", t, rotation=False), p(t), atol=1e-12)
    # outside the range: clamped to the end values
    np.testing.assert_allclose(sample_keyframes(kt, values, "CUBICSPLINE", np.array([-1.0, 3.0]), False),
                               p(np.array([0.0, 2.25])), atol=1e-12)  # fmt: skip


def test_cubic_rotations_are_normalised_and_single_keys_are_constant():
    q = np.array([[0, 0, 0, 0], [0, 0, 0, 2.0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0.6, 0, 0.8], [0, 0, 0, 0]])
    out = sample_keyframes(np.array([0.0, 1.0]), q, "CUBICSPLINE", np.linspace(0, 1, 5), rotation=True)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0)
    one = sample_keyframes(np.array([0.5]), np.array([[1.0, 2.0]]), "LINEAR", np.array([0.0, 0.5, 9.0]), False)
    assert one.tolist() == [[1.0, 2.0]] * 3


def test_clip_sample_times():
    np.testing.assert_allclose(clip_sample_times(0.0, 1.0, 4, []), [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(clip_sample_times(0.5, 1.6, 2, []), [0.5, 1.0, 1.5, 1.6])  # the end is a frame
    np.testing.assert_allclose(clip_sample_times(0.0, 1.0 - 1e-9, 10, [])[-1], 1.0 - 1e-9)
    assert len(clip_sample_times(0.0, 1.0 - 1e-9, 10, [])) == 11  # no near-duplicate last frame
    np.testing.assert_allclose(clip_sample_times(0, 1, None, [np.array([0.0, 0.5]), np.array([0.5, 0.7, 1.0])]),
                               [0.0, 0.5, 0.7, 1.0])  # fmt: skip
    for bad in (0, -1, math.inf, math.nan):
        with pytest.raises(ValueError, match="fps: expected a positive number or None"):
            clip_sample_times(0, 1, bad, [])


# ------------------------------------------------------------------------------------------ read_clips
def _file(tmp_path, arrays, animations, name="a.gltf", normalized=()):
    blob, views, accessors = b"", [], []
    for i, (a, ctype, typ) in enumerate(arrays):
        raw = np.ascontiguousarray(a).tobytes()
        blob += b"\0" * (-len(blob) % 4)
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(raw)})
        blob += raw
        acc = {"bufferView": i, "componentType": ctype, "count": int(a.shape[0]), "type": typ}
        if i in normalized:
            acc["normalized"] = True
        accessors.append(acc)
    nodes = [{"name": "hip", "children": [1]}, {"name": "knee"}, {"name": "body", "mesh": 0}, {"name": "lamp"}]
    doc = {"asset": {"version": "2.0"}, "nodes": nodes, "meshes": [{"primitives": [{"attributes": {}}]}],
           "animations": animations, "bufferViews": views, "accessors": accessors,
           "buffers": [{"uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode(),
                        "byteLength": len(blob)}]}  # fmt: skip
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return GltfFile(path)


F, SCALAR, VEC3, VEC4 = 5126, "SCALAR", "VEC3", "VEC4"
TIMES = (np.array([0.0, 1.0], "<f4"), F, SCALAR)
ROT = (np.array([[0, 0, 0, 1], [0, 0, 1, 0]], "<f4"), F, VEC4)
REST_T = np.array([[0.0, 0, 0], [0, 1, 0]])


def _clips(f, fps=2.0):
    rest_r = np.array([[0.0, 0, 0, 1], [0, 0, 0, 1]])
    return read_clips(f, [0, 1], ["hip", "knee"], rest_r, REST_T, np.ones((2, 3)), {2}, fps)


def _anim(channels, samplers=None, name="walk"):
    return {"name": name, "channels": channels, "samplers": samplers or [{"input": 0, "output": 1}]}


def test_a_rotation_clip_is_sampled_and_other_joints_stay_at_rest(tmp_path):
    f = _file(tmp_path, [TIMES, ROT], [_anim([{"sampler": 0, "target": {"node": 1, "path": "rotation"}}]),
                                      _anim([{"sampler": 0, "target": {"node": 0, "path": "rotation"}}])])  # fmt: skip
    poses, times = _clips(f)
    assert list(poses) == ["walk", "walk_1"]  # a repeated clip name gets the animation index
    assert poses["walk"].shape == (3, 2, 4) and times["walk"].tolist() == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(poses["walk"][:, 0], np.broadcast_to([0, 0, 0, 1.0], (3, 4)))
    np.testing.assert_allclose(poses["walk"][1, 1], [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-7)


def test_integer_rotations_must_be_normalized(tmp_path):
    rot = (np.array([[0, 0, 0, 32767], [0, 0, 32767, 0]], "<i2"), 5122, VEC4)
    anim = [_anim([{"sampler": 0, "target": {"node": 1, "path": "rotation"}}])]
    with pytest.raises(GltfError, match="integer rotations must be normalized"):
        _clips(_file(tmp_path, [TIMES, rot], anim))
    poses, _ = _clips(_file(tmp_path, [TIMES, rot], anim, name="n.gltf", normalized={1}))
    np.testing.assert_allclose(poses["walk"][-1, 1], [0, 0, 1, 0], atol=1e-9)


def test_rest_valued_translation_channels_pass_and_moving_ones_warn(tmp_path):
    still = (np.array([[0, 1, 0], [0, 1, 0]], "<f4"), F, VEC3)
    moving = (np.array([[0, 1, 0], [0, 2, 0]], "<f4"), F, VEC3)
    samplers = [{"input": 0, "output": 1}, {"input": 0, "output": 2}, {"input": 0, "output": 3}]
    channels = [{"sampler": 0, "target": {"node": 1, "path": "rotation"}},
                {"sampler": 1, "target": {"node": 1, "path": "translation"}}]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _clips(_file(tmp_path, [TIMES, ROT, still, moving], [_anim(channels, samplers)]))
    channels[1]["sampler"] = 2
    with pytest.warns(UserWarning, match=r"translation channel of joint 'knee' .*max deviation 1.*dropped"):
        _clips(_file(tmp_path, [TIMES, ROT, still, moving], [_anim(channels, samplers)], name="m.gltf"))


def test_channels_on_other_nodes_and_paths_warn_or_are_refused(tmp_path):
    arrays = [TIMES, ROT]
    with pytest.warns(UserWarning, match="'lamp', which is not a skin joint, ignored"):
        poses, _ = _clips(_file(tmp_path, arrays, [_anim([{"sampler": 0, "target": {"node": 3, "path": "rotation"}}])]))
    assert poses == {}  # no joint rotation channel: no clip
    with pytest.raises(GltfError, match="morph-target \\(weights\\) animation of the skinned mesh node 'body'"):
        _clips(_file(tmp_path, arrays, [_anim([{"sampler": 0, "target": {"node": 2, "path": "weights"}}])], "w.gltf"))
    with pytest.warns(UserWarning, match="targets no node; ignored"):
        _clips(_file(tmp_path, arrays, [_anim([{"sampler": 0, "target": {"path": "rotation"}}])], "x.gltf"))


KNEE = {"sampler": 0, "target": {"node": 1, "path": "rotation"}}


def _sampler(interpolation):
    return [{"input": 0, "output": 1, "interpolation": interpolation}]


@pytest.mark.parametrize(
    ("channels", "samplers", "arrays", "message"),
    [
        ([{"sampler": 0, "target": {"node": 9, "path": "rotation"}}], None, None, "target node 9 does not exist"),
        ([KNEE, KNEE], None, None, "a second channel animates the rotation of 'knee'"),
        ([{**KNEE, "sampler": 3}], None, None, r"sampler 3 does not exist \(1 samplers\)"),
        ([KNEE], _sampler("SMOOTH"), None, "interpolation 'SMOOTH', expected one of"),
        ([KNEE], None, [(np.array([0.0, 0.0], "<f4"), F, SCALAR), ROT],
         "keyframe times must increase strictly, got 0.0 then 0.0"),
        ([KNEE], None, [TIMES, (np.array([[0, 0, 0, 1], [0, 0, 0, 0]], "<f4"), F, VEC4)],
         "zero-length rotation quaternion at keyframe 1"),
        ([KNEE], _sampler("CUBICSPLINE"), None, "count 2, expected 6"),
    ],
)  # fmt: skip
def test_bad_channels_are_refused_naming_the_clip_and_channel(tmp_path, channels, samplers, arrays, message):
    f = _file(tmp_path, arrays or [TIMES, ROT], [_anim(channels, samplers)])
    with pytest.raises(GltfError, match="animation 'walk' channel [01][: ].*" + message):
        _clips(f)


def test_a_clip_too_long_for_its_fps_is_refused(tmp_path):
    times = (np.array([0.0, 1e6], "<f4"), F, SCALAR)
    f = _file(tmp_path, [times, ROT], [_anim([{"sampler": 0, "target": {"node": 1, "path": "rotation"}}])])
    with pytest.raises(GltfError, match=f"more than {MAX_CLIP_FRAMES} frames"):
        _clips(f, fps=30.0)
    poses, times = _clips(f, fps=None)  # the keyframes themselves
    assert times["walk"].tolist() == [0.0, 1e6]
