"""Evaluate an exported rig from ``rig.glb`` + ``controller.onnx`` alone, as a game engine would.

Only numpy, onnxruntime and pygltflib are used: this module must not import torch nor any
training module of torchrig (a test runs it in a subprocess and checks ``sys.modules``). It
stands for a game engine, so its rotation math is numpy by necessity and kept minimal
(quaternion -> matrix and ``T @ R @ S``, in :mod:`torchrig.gltf.nodes`); everywhere else torchrig's
rotation math lives in :mod:`torchrig.rotations`.

One evaluation (docs/design.md section 4): write the joint rotations to the skin's first ``J`` joint
nodes, run the controller, write its outputs to the ``H`` helper nodes' local TRS, compute
global transforms over the glTF node tree, then skin exactly as glTF does:
``M_b = inv(G_mesh) @ G_b @ IBM_b`` and ``v' = sum_n sum_k w_k M_{j_k} v`` over
``JOINTS_n``/``WEIGHTS_n`` (linear blend skinning), batched over poses and vertices.

Input rotations must be finite and of non-zero norm (else :class:`PoseError`); unnormalised ones
are normalised before the controller and the skinning see them.
Broken files raise :class:`RigFileError`: a truncated or malformed ``rig.glb``, a ``controller.onnx``
that onnxruntime cannot load or run, or one whose inputs/outputs are not :mod:`torchrig.contract`'s.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnxruntime as ort

from torchrig.contract import EXPORT_FILES, ONNX_DTYPE, ONNX_INPUT, ONNX_OUTPUT_TAILS, ONNX_OUTPUTS, check_onnx_io
from torchrig.errors import TorchrigError
from torchrig.rig_glb import RigFile, RigFileError, read_rig_glb, trs_np

__all__ = ["RuntimeRig", "OnnxController", "RigFileError", "PoseError", "read_rig_glb", "ONNX_INPUT", "ONNX_OUTPUTS"]

_ORT_TYPES = {"tensor(float)": "float32", "tensor(double)": "float64", "tensor(float16)": "float16"}


class PoseError(TorchrigError, ValueError):
    """Rotations or helper TRS given to the runtime that it cannot evaluate (shape, NaN/inf, zero quaternion)."""


def check_quaternions(q: np.ndarray, name: str) -> None:
    """Raise :class:`PoseError` unless every quaternion ``(..., 4)`` is finite and of non-zero norm.

    Merely unnormalised quaternions are accepted (callers normalise them).
    """
    if not np.isfinite(q).all():
        first = tuple(int(i) for i in np.argwhere(~np.isfinite(q))[0])
        raise PoseError(f"{name}: non-finite value (NaN or inf) at index {first}")
    norm = np.linalg.norm(q, axis=-1)
    if q.size and not (norm > 1e-6).all():
        first = tuple(int(i) for i in np.argwhere(~(norm > 1e-6))[0])
        raise PoseError(f"{name}: zero-norm quaternion at index {first} (not a rotation)")


# --------------------------------------------------------------------------- controller
def _describe(args) -> list[dict]:
    return [{"name": a.name, "dtype": _ORT_TYPES.get(a.type, a.type), "shape": list(a.shape)} for a in args]


class OnnxController:
    """The exported controller: ``rotations (N, J, 4)`` -> helper local TRS, checked against the contract.

    Args:
        path: ``controller.onnx``.
        threads: onnxruntime intra-op threads (default: onnxruntime's choice).

    Raises:
        RigFileError: a missing or unreadable file, or inputs/outputs that are not :mod:`torchrig.contract`'s.
    """

    def __init__(self, path: str | os.PathLike, threads: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise RigFileError(f"{self.path}: no such file")
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(self.path), opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's pybind errors (InvalidProtobuf, Fail, InvalidGraph, ...) share no base
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            raise RigFileError(f"{self.path}: not a loadable ONNX model ({type(e).__name__}: {first})") from None
        try:
            self.num_joints, self.num_helpers = check_onnx_io(
                _describe(self.session.get_inputs()), _describe(self.session.get_outputs())
            )
        except ValueError as e:
            raise RigFileError(f"{self.path}: not a torchrig controller: {e}") from None

    def __call__(self, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Helper ``translation (N, H, 3)``, ``rotation (N, H, 4)``, ``scale (N, H, 3)`` (float32)."""
        r = np.ascontiguousarray(rotations, dtype=np.float32)
        if r.ndim != 3 or r.shape[2] != 4 or (self.num_joints is not None and r.shape[1] != self.num_joints):
            raise PoseError(f"rotations: expected shape (N, {self.num_joints or 'J'}, 4), got {r.shape}")
        if self.num_helpers == 0:
            N = r.shape[0]
            return np.zeros((N, 0, 3), np.float32), np.zeros((N, 0, 4), np.float32), np.zeros((N, 0, 3), np.float32)
        try:
            outs = self.session.run(list(ONNX_OUTPUTS), {ONNX_INPUT: r})
        except Exception as e:  # onnxruntime's pybind errors: a graph that loads but cannot run
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else ""
            raise RigFileError(f"{self.path}: the controller failed to run ({type(e).__name__}: {first})") from None
        H = self.num_helpers if self.num_helpers is not None else outs[0].shape[1]
        for name, o in zip(ONNX_OUTPUTS, outs, strict=True):
            if o.shape != (r.shape[0], H, ONNX_OUTPUT_TAILS[name]) or o.dtype != np.dtype(ONNX_DTYPE):
                raise RigFileError(
                    f"{self.path}: output {name!r} is {o.dtype} {o.shape}, expected {ONNX_DTYPE} "
                    f"{(r.shape[0], H, ONNX_OUTPUT_TAILS[name])}"
                )
            if not np.isfinite(o).all():
                raise RigFileError(f"{self.path}: output {name!r} is not finite for finite input rotations")
        return tuple(np.asarray(o, dtype=np.float32) for o in outs)


# --------------------------------------------------------------------------- the runtime rig
class RuntimeRig:
    """An exported rig evaluated from its files: ``RuntimeRig(export_dir)`` or ``RuntimeRig.load(glb, onnx)``.

    Attributes:
        joint_names, helper_names: ``J`` and ``H`` names (skin order).
        num_joints, num_helpers: ``J``, ``H``.
        bind_vertices: ``(V, 3)``; faces ``(F, 3)``; weight_indices / weight_values ``(V, 4n)``: every skinned
            mesh of ``rig.glb`` concatenated (file order), deformed together into the first mesh node's space.
        meshes: per mesh ``{"name", "node", "mesh_name", "vertex_offset", "vertex_count", "face_offset",
            "face_count", "primitives"}`` (its rows of ``bind_vertices`` / ``faces`` and of :meth:`deform`).
    """

    def __init__(self, export_dir: str | os.PathLike, threads: int | None = None) -> None:
        d = Path(export_dir)
        self._setup(d / EXPORT_FILES["glb"], d / EXPORT_FILES["onnx"], threads)

    @classmethod
    def load(cls, glb_path: str | os.PathLike, onnx_path: str | os.PathLike, threads: int | None = None) -> RuntimeRig:
        """The rig of ``glb_path`` driven by the controller ``onnx_path``."""
        rig = cls.__new__(cls)
        rig._setup(Path(glb_path), Path(onnx_path), threads)
        return rig

    def _setup(self, glb: Path, onnx: Path, threads: int | None) -> None:
        self.controller_model = OnnxController(onnx, threads)
        self.glb = RigFile(glb, self.controller_model.num_joints)
        g = self.glb
        if self.controller_model.num_helpers not in (None, g.num_helpers):
            raise RigFileError(
                f"{onnx}: the controller drives {self.controller_model.num_helpers} helpers but {glb} has "
                f"{g.num_helpers} skin joints after its {g.num_joints} skeleton joints"
            )
        if self.controller_model.num_helpers is None:  # symbolic H in the file: the skin tells it
            self.controller_model.num_helpers = g.num_helpers
        self.num_joints, self.num_helpers = g.num_joints, g.num_helpers
        self.joint_names, self.helper_names = g.names[: g.num_joints], g.names[g.num_joints :]
        self.bind_vertices, self.faces = g.positions, g.faces
        self.weight_indices, self.weight_values = g.joints, g.weights
        self.meshes = [dict(m) for m in g.meshes]

    @property
    def num_vertices(self) -> int:
        return int(self.bind_vertices.shape[0])

    def _check_rotations(self, rotations: np.ndarray) -> np.ndarray:
        """``rotations`` as unit float64 ``(N, J, 4)``: finite, non-zero quaternions (else :class:`PoseError`),
        normalised here so that the controller and the skinning see the same rotation."""
        r = np.asarray(rotations, dtype=np.float64)
        if r.ndim != 3 or r.shape[1:] != (self.num_joints, 4):
            raise PoseError(f"rotations: expected shape (N, {self.num_joints}, 4), got {r.shape}")
        check_quaternions(r, "rotations")
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    def predict_helpers(self, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run ``controller.onnx``: ``rotations (N, J, 4)`` -> helper T ``(N, H, 3)``, R ``(N, H, 4)``, S ``(N, H, 3)``.

        (Named ``controller`` before; ``controller_model`` is the :class:`OnnxController` it runs.)
        """
        return self.controller_model(self._check_rotations(rotations))

    def node_globals(
        self,
        rotations: np.ndarray,
        helper_translation: np.ndarray | None = None,
        helper_rotation: np.ndarray | None = None,
        helper_scale: np.ndarray | None = None,
    ) -> np.ndarray:
        """Global transforms of every glTF node ``(N, nodes, 4, 4)`` for joint rotations ``(N, J, 4)``.

        Helper TRS ``(N, H, 3 | 4 | 3)`` default to the controller's outputs for ``rotations``.
        """
        r = self._check_rotations(rotations)
        g, J, N = self.glb, self.num_joints, r.shape[0]
        if helper_translation is None or helper_rotation is None or helper_scale is None:
            ct, cq, cs = self.controller_model(r)
            helper_translation = ct if helper_translation is None else helper_translation
            helper_rotation = cq if helper_rotation is None else helper_rotation
            helper_scale = cs if helper_scale is None else helper_scale
        ht, hq, hs = (np.asarray(x, dtype=np.float64) for x in (helper_translation, helper_rotation, helper_scale))
        for name, x, c in [("helper_translation", ht, 3), ("helper_rotation", hq, 4), ("helper_scale", hs, 3)]:
            if x.shape != (N, self.num_helpers, c):
                raise PoseError(f"{name}: expected shape ({N}, {self.num_helpers}, {c}), got {x.shape}")
            if not np.isfinite(x).all():
                raise PoseError(f"{name}: non-finite value (NaN or inf)")
        check_quaternions(hq, "helper_rotation")
        local = np.repeat(g.base_local[None], N, axis=0)
        # an engine writes the pose and the controller outputs to the nodes' TRS, then recomputes globals
        local[:, g.skin_nodes[:J]] = trs_np(g.rest_t[:J], r, g.rest_s[:J])
        if self.num_helpers:
            local[:, g.skin_nodes[J:]] = trs_np(ht, hq, hs)
        return g.globals(local)

    def skin_matrices(self, rotations: np.ndarray, *helper_trs: np.ndarray | None) -> np.ndarray:
        """glTF skinning matrices ``inv(G_mesh) @ G_b @ IBM_b``: ``(N, J + H, 4, 4)``."""
        glob = self.node_globals(rotations, *helper_trs)
        mesh_inv = np.linalg.inv(glob[:, self.glb.mesh_node])
        return mesh_inv[:, None] @ glob[:, self.glb.skin_nodes] @ self.glb.ibm

    def deform(
        self,
        rotations: np.ndarray,
        helper_translation: np.ndarray | None = None,
        helper_rotation: np.ndarray | None = None,
        helper_scale: np.ndarray | None = None,
        chunk: int = 1_000_000,
    ) -> np.ndarray:
        """Skinned vertices ``(N, V, 3)`` float64 for joint rotations ``(N, J, 4)``.

        Args:
            rotations: local joint rotations, xyzw, skin joint order (finite, non-zero; normalised).
            helper_translation, helper_rotation, helper_scale: optional helper TRS
                ``(N, H, 3 | 4 | 3)`` overriding the controller (default: run ``controller.onnx``).
            chunk: about how many (pose, vertex) pairs to blend at once (bounds memory).
        """
        r = self._check_rotations(rotations)
        helpers = (helper_translation, helper_rotation, helper_scale)
        V = self.num_vertices
        step = max(1, chunk // max(1, V))
        out = np.empty((r.shape[0], V, 3))
        # LBS as one GEMM (torchrig.skinning.lbs_gemm): v'_ni = sum_{b,c} M_nb[:, c] U_{i,4b+c}, U = W_ib [v_i; 1]_c
        B = self.num_joints + self.num_helpers
        dense = np.zeros((V, B))
        np.add.at(dense, (np.arange(V)[:, None], self.weight_indices), self.weight_values)
        U = (dense[:, :, None] * np.concatenate([self.bind_vertices, np.ones((V, 1))], 1)[:, None, :]).reshape(V, 4 * B)
        for a in range(0, r.shape[0], step):
            sl = slice(a, a + step)
            m = self.skin_matrices(r[sl], *(None if x is None else np.asarray(x)[sl] for x in helpers))[:, :, :3]
            n = m.shape[0]
            out[sl] = (U @ m.transpose(1, 3, 0, 2).reshape(4 * B, 3 * n)).reshape(V, n, 3).transpose(1, 0, 2)
        return out

    def animations(self) -> dict[str, dict[str, np.ndarray]]:
        """Baked clips of ``rig.glb`` on one LINEAR time grid: ``{name: {"times" (T,), "rotations"
        (T, J, 4), "helper_translation" (T, H, 3), "helper_rotation" (T, H, 4), "helper_scale" (T, H, 3)}}``
        (untargeted tracks hold the rest values)."""
        return self.glb.animations()
