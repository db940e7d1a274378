"""Fuzz the readers (issue 9 item 4): glTF source reader, ``.npz`` reader, runtime loader.

Seeded mutations of valid files: truncations, bit flips, overwritten byte runs and random JSON edits
(a value replaced by another type or an extreme number, a key deleted, an array element duplicated or
dropped). Every case must end in a correct load or the package's own error (a ``TorchrigError``
subclass): never another exception, never a hang (each case runs under a wall-clock alarm).
About 340 cases in all, a few seconds on one core.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import struct
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrig.errors import TorchrigError
from torchrig.gltf.reader import split_glb
from torchrig.gltf.writer import glb_bytes
from torchrig.io.gltf import read_gltf
from torchrig.io.npz import load_baked
from torchrig.runtime import RuntimeRig

ASSETS = Path(__file__).parents[1] / "assets"
CASE_SECONDS = 10  # a case that runs longer is a hang

#: replacement values of a JSON edit: other types, extreme and invalid numbers
VALUES = [None, -1, 0, 1, 3, 2**31, 2**62, -(2**40), 1e308, -1e-300, 0.5, "x", "", [], [0], [1, 2, 3], {}, {"a": 1},
          True, [0.0] * 16, [1e30] * 4]  # fmt: skip


@contextlib.contextmanager
def deadline(seconds: int, what: str) -> Iterator[None]:
    def fail(signum, frame):
        raise TimeoutError(f"{what}: no result after {seconds} s (a hang)")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def run_case(what: str, load: Callable[[], object]) -> str:
    """``"ok"`` or ``"error"``; anything but a TorchrigError (or a hang) fails the test naming the case."""
    with deadline(CASE_SECONDS, what), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            load()
        except TorchrigError:
            return "error"
        except Exception as e:  # the point of the test: name the case that escaped
            raise AssertionError(f"{what}: {type(e).__name__}: {e}") from e
    return "ok"


# --- mutations --------------------------------------------------------------------------------------
def mutate_bytes(data: bytes, rng: np.random.Generator) -> tuple[bytes, str]:
    kind = rng.integers(3)
    if kind == 0:
        cut = int(rng.integers(0, len(data)))
        return data[:cut], f"truncated at {cut}"
    out = bytearray(data)
    if kind == 1:
        pos = rng.integers(0, len(out), size=int(rng.integers(1, 9)))
        for p in pos:
            out[p] ^= 1 << int(rng.integers(8))
        return bytes(out), f"bit flips at {sorted(pos.tolist())}"
    start = int(rng.integers(0, len(out)))
    n = int(rng.integers(1, 64))
    out[start : start + n] = rng.integers(0, 256, size=len(out[start : start + n]), dtype=np.uint8).tobytes()
    return bytes(out), f"{n} random bytes at {start}"


def _paths(doc: object, prefix: tuple = ()) -> list[tuple]:
    """Every path (keys / indices) into a JSON document, except into base64 strings."""
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list) and len(doc) <= 64:  # long numeric arrays: a few entries are enough
        for i, v in enumerate(doc):
            out += _paths(v, prefix + (i,))
    return out


def mutate_json(doc: dict, rng: np.random.Generator) -> tuple[dict, str]:
    doc = json.loads(json.dumps(doc))
    paths = _paths(doc)
    path = paths[int(rng.integers(len(paths)))]
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    op = rng.integers(4)
    if op == 0 and isinstance(parent, dict):
        del parent[key]
        return doc, f"deleted {path}"
    if op == 1 and isinstance(parent[key], list) and parent[key]:
        item = parent[key][int(rng.integers(len(parent[key])))]
        parent[key].append(item) if rng.integers(2) else parent[key].pop()
        return doc, f"resized list {path}"
    if op == 2 and isinstance(parent[key], int | float) and not isinstance(parent[key], bool):
        parent[key] = parent[key] + int(rng.choice([-2, -1, 1, 2, 1000]))
        return doc, f"shifted number {path}"
    value = VALUES[int(rng.integers(len(VALUES)))]
    parent[key] = value
    return doc, f"set {path} = {value!r:.30}"


def glb_with_json(data: bytes, doc: dict) -> bytes:
    _, binary = split_glb(data)
    return glb_bytes(json.dumps(doc).encode(), binary or b"")


def glb_json(data: bytes) -> dict:
    return json.loads(split_glb(data)[0])


# --- glTF source reader -----------------------------------------------------------------------------
def _gltf_load(path: Path) -> Callable[[], object]:
    def load() -> None:
        src = read_gltf(path, dtype=torch.float64)
        for t in (src.bind_vertices, src.inverse_bind, src.weight_values, *src.animations.values()):
            assert torch.isfinite(t).all()

    return load


@pytest.mark.parametrize("asset,cases", [("SimpleSkin.gltf", 90), ("RiggedSimple.glb", 90)])
def test_fuzz_gltf_reader(tmp_path, asset, cases):
    rng = np.random.default_rng(9)
    data = (ASSETS / asset).read_bytes()
    is_glb = asset.endswith(".glb")
    doc = glb_json(data) if is_glb else json.loads(data)
    results = []
    for i in range(cases):
        if i % 3 == 2:  # one in three: raw bytes; otherwise a JSON edit (re-packed for the .glb)
            mutated, how = mutate_bytes(data, rng)
        else:
            edited, how = mutate_json(doc, rng)
            mutated = glb_with_json(data, edited) if is_glb else json.dumps(edited).encode()
        path = tmp_path / f"case{i}{Path(asset).suffix}"
        path.write_bytes(mutated)
        results.append(run_case(f"{asset} case {i} ({how})", _gltf_load(path)))
        path.unlink()
    # the mutations reach both outcomes: they are neither all harmless nor all fatal at the first check
    assert 0 < results.count("ok") < cases and results.count("error") > cases // 4, results


# --- .npz reader ------------------------------------------------------------------------------------
def small_npz() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 3, 4))
    return {
        "rest_vertices": rng.normal(size=(6, 3)),
        "faces": np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]]),
        "joint_names": np.array(["root", "mid", "tip"]),
        "parents": np.array([-1, 0, 1]),
        "rest_translations": rng.normal(size=(3, 3)),
        "rest_rotations": np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)),
        "rest_scales": np.ones((3, 3)),
        "poses": q / np.linalg.norm(q, axis=-1, keepdims=True),
        "vertices": rng.normal(size=(5, 6, 3)),
        "weights": rng.random(size=(6, 3)),
        "root_transform": np.eye(4),
    }


NPZ_VALUES = [np.zeros(0), np.zeros((0, 3)), np.array(np.nan), np.array([np.inf, 1.0]), np.array(["a", "b"]),
              np.array([True]), np.full((6, 3), 1e308), np.zeros((4, 4)), np.array([-1, 5, 2**40]),
              np.zeros((5, 3, 4)), np.ones((2, 2, 2, 2))]  # fmt: skip


def mutate_npz(arrays: dict, rng: np.random.Generator) -> tuple[dict, str]:
    arrays = {k: v.copy() for k, v in arrays.items()}
    key = sorted(arrays)[int(rng.integers(len(arrays)))]
    op = rng.integers(4)
    if op == 0:
        del arrays[key]
        return arrays, f"dropped {key}"
    if op == 1:
        arrays[key] = NPZ_VALUES[int(rng.integers(len(NPZ_VALUES)))]
        return arrays, f"replaced {key} by {arrays[key].dtype} {arrays[key].shape}"
    a = arrays[key]
    if op == 2 and a.dtype.kind == "f" and a.size:
        a.flat[int(rng.integers(a.size))] = rng.choice([0.0, np.nan, -np.inf, 1e300, -3.0])
        return arrays, f"one value of {key} changed"
    if a.ndim and a.shape[0] > 1:
        arrays[key] = a[: int(rng.integers(a.shape[0]))]
        return arrays, f"{key} cut to {arrays[key].shape}"
    arrays[key] = a.astype(np.float32) if a.dtype.kind == "f" else a
    return arrays, f"{key} as float32"


def test_fuzz_npz_reader(tmp_path):
    rng = np.random.default_rng(11)
    base = small_npz()
    good = tmp_path / "good.npz"
    np.savez(good, **base)
    load_baked(good)  # the starting point loads
    data = good.read_bytes()
    results = []
    for i in range(80):
        path = tmp_path / f"case{i}.npz"
        if i % 2:
            mutated, how = mutate_bytes(data, rng)
            path.write_bytes(mutated)
        else:
            arrays, how = mutate_npz(base, rng)
            np.savez(path, **arrays)
        results.append(run_case(f"npz case {i} ({how})", lambda p=path: load_baked(p, dtype=torch.float64)))
        path.unlink()
    assert 0 < results.count("ok") < 80 and results.count("error") > 20, results


# --- runtime loader ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """An export directory of a small rig (J = 4, H = 2) with a fitted controller and a baked clip."""
    from rig_factory import TinyController, make_clip, make_rig

    from torchrig.controller import LassoController
    from torchrig.export.bundle import write_export
    from torchrig.rotations import random_quat

    rig = make_rig(K=4, H=2)
    r = random_quat(40, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    with torch.no_grad():
        t, q, s = (x.double() for x in TinyController(rig)(r.float()))
    rest = (rig.helper_rest_translation, rig.helper_rest_rotation, rig.helper_rest_scale)
    module = LassoController(alpha=1e-4, degree=1).fit(r, rig.skeleton, t, q, s, *rest).to_module()
    clip = {k: v for k, v in make_clip(rig).items() if k in ("times", "rotations")}
    out = tmp_path_factory.mktemp("fuzz") / "export"
    write_export(out, rig, module, {"kind": "fuzz"}, animations={"clip": clip})
    return out


def test_fuzz_runtime_loader(tmp_path, exported):
    rng = np.random.default_rng(13)
    glb, onnx = (exported / "rig.glb").read_bytes(), (exported / "controller.onnx").read_bytes()
    doc = glb_json(glb)
    poses = np.tile([0.0, 0.0, 0.0, 1.0], (2, 4, 1)) + rng.normal(scale=0.3, size=(2, 4, 4))

    def load(folder: Path) -> None:
        rt = RuntimeRig(folder)
        out = rt.deform(poses)
        assert out.shape == (2, rt.num_vertices, 3) and np.isfinite(out).all()
        rt.animations()

    results = []
    for i in range(80):
        folder = tmp_path / f"case{i}"
        shutil.copytree(exported, folder)
        part = i % 4
        if part == 0:
            edited, how = mutate_json(doc, rng)
            (folder / "rig.glb").write_bytes(glb_with_json(glb, edited))
        elif part == 1:
            mutated, how = mutate_bytes(glb, rng)
            (folder / "rig.glb").write_bytes(mutated)
        elif part == 2:  # the binary chunk only: accessors decode to other values
            binary = bytearray(split_glb(glb)[1])
            for p in rng.integers(0, len(binary), size=8):
                binary[p] ^= 1 << int(rng.integers(8))
            (folder / "rig.glb").write_bytes(glb_bytes(json.dumps(doc).encode(), bytes(binary)))
            how = "8 bit flips in the BIN chunk"
        else:
            mutated, how = mutate_bytes(onnx, rng)
            (folder / "controller.onnx").write_bytes(mutated)
        results.append(run_case(f"runtime case {i} ({how})", lambda f=folder: load(f)))
        shutil.rmtree(folder)
    assert 0 < results.count("ok") < 80 and results.count("error") > 20, results


def test_glb_helpers_round_trip():
    """The fuzz test's own re-packing keeps a valid GLB valid (so a JSON edit is the only change)."""
    data = (ASSETS / "RiggedSimple.glb").read_bytes()
    again = glb_with_json(data, glb_json(data))
    assert split_glb(again)[1] == split_glb(data)[1]
    assert struct.unpack_from("<I", again, 8)[0] == len(again)
    read_gltf_result = read_gltf(ASSETS / "RiggedSimple.glb")
    assert read_gltf_result.bind_vertices.shape == (160, 3)
