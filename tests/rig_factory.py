"""Small rigs, clips, a tiny ONNX controller and a minimal baked ``.npz``, shared by the export, runtime and
reader tests."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from torchrig.rig import ConvertedRig
from torchrig.rotations import axis_angle_to_quat, quat_multiply, quat_normalize, random_quat, trs_to_matrix
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

OUTPUTS = ["helper_translation", "helper_rotation", "helper_scale"]


def make_rig(
    K: int = 4, H: int = 2, seed: int = 0, dtype: torch.dtype = torch.float64, transforms: bool = True
) -> ConvertedRig:
    """4 joints (hips > spine > head, hips > arm), a 4x8 cylinder (32 vertices), H helpers on spine/arm.

    Non-trivial everywhere: root and mesh transforms, rest rotations and (non-uniform) scales,
    bind pose != rest pose, helper rest TRS, random sparse weights with a duplicate index.
    """
    g = torch.Generator().manual_seed(seed)
    J = 4
    t = torch.tensor([[0.1, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.8, 0.1], [0.6, 0.1, 0.0]], dtype=dtype)
    q = quat_normalize(torch.tensor([[0, 0, 0, 1.0], [0.1, 0, 0.05, 1], [0, 0.2, 0, 1], [0.05, 0.05, 0.3, 1]]))
    s = torch.tensor([[1, 1, 1], [1.2, 1.2, 1.2], [1, 1, 1], [1.1, 0.8, 1.3]], dtype=dtype)
    eye = torch.eye(4, dtype=dtype)
    root = trs_to_matrix(
        torch.tensor([0.5, -0.2, 0.3], dtype=dtype),
        quat_normalize(torch.tensor([0.1, 0.3, 0, 1], dtype=dtype)),
        2 * s[2],
    )
    mesh = trs_to_matrix(
        torch.tensor([-0.3, 0.1, 0.2], dtype=dtype),
        quat_normalize(torch.tensor([0, 0, 0.2, 1], dtype=dtype)),
        1.5 * s[0],
    )
    root, mesh = (root.to(dtype), mesh.to(dtype)) if transforms else (eye, eye)
    sk = Skeleton(["hips", "spine", "head", "arm"], [-1, 0, 1, 0], t, q.to(dtype), s, root_transform=root)
    bind = quat_multiply(sk.rest_rotations, quat_normalize(torch.tensor([0.05, 0.0, 0.02, 1.0], dtype=dtype)))
    ibm = torch.linalg.inv(sk.forward_kinematics(bind)) @ mesh  # bind vertices are mesh-space, posed at `bind`
    ibm[:, 3, :3] += 1e-9  # what an inverse computed elsewhere may leave; rig.glb must carry exactly 0 0 0 1
    nu, nv = 4, 8
    u, v = torch.meshgrid(torch.linspace(0, 0.75, nu), torch.linspace(0, 1, nv), indexing="ij")
    verts = torch.stack([0.3 * torch.cos(2 * math.pi * u), 2.0 * v, 0.3 * torch.sin(2 * math.pi * u)], -1)
    verts = verts.reshape(-1, 3).to(dtype)
    faces = [[a * nv + b, (a + 1) * nv + b, a * nv + b + 1] for a in range(nu - 1) for b in range(nv - 1)]
    faces += [[a * nv + b + 1, (a + 1) * nv + b, (a + 1) * nv + b + 1] for a in range(nu - 1) for b in range(nv - 1)]
    V, B = verts.shape[0], J + H
    if K <= B:
        idx = torch.stack([torch.randperm(B, generator=g)[:K] for _ in range(V)])
    else:
        idx = torch.randint(0, B, (V, K), generator=g)
    w = -torch.log(torch.rand(V, K, generator=g, dtype=torch.float64))
    w[1, -1] = 0.0  # an unused slot
    idx[0, 1] = idx[0, 0]  # a duplicate index
    w = (w / w.sum(1, keepdim=True)).to(dtype)
    helper = {
        "helper_parents": torch.tensor([1, 3][:H], dtype=torch.long),
        "helper_rest_translation": torch.tensor([[0.1, 0.4, 0.2], [0.0, 0.2, -0.1]], dtype=dtype)[:H],
        "helper_rest_rotation": quat_normalize(torch.tensor([[0.2, 0, 0, 1], [0, 0.1, 0.3, 1]], dtype=dtype))[:H],
        "helper_rest_scale": torch.tensor([[1.0, 0.9, 1.1], [1.2, 1.0, 0.8]], dtype=dtype)[:H],
    }
    return ConvertedRig(SkinnedMesh(sk, verts, torch.tensor(faces), ibm, mesh), idx, w, **helper)


def bind_rotations(rig: ConvertedRig) -> torch.Tensor:
    """The bind pose of :func:`make_rig` ``(J, 4)``."""
    q = torch.tensor([0.05, 0.0, 0.02, 1.0], dtype=rig.skeleton.dtype)
    return quat_multiply(rig.skeleton.rest_rotations, quat_normalize(q))


class TinyController(nn.Module):
    """The ONNX contract with a fixed, smooth map: helper TRS = rest TRS perturbed by one joint's quaternion."""

    def __init__(self, rig: ConvertedRig, driver: int = 1) -> None:
        super().__init__()
        H = rig.num_helpers
        g = torch.Generator().manual_seed(1)
        self.driver, self.num_joints = driver, rig.skeleton.num_joints
        self.register_buffer("rt", rig.helper_rest_translation.float())
        self.register_buffer("rq", rig.helper_rest_rotation.float())
        self.register_buffer("rs", rig.helper_rest_scale.float())
        self.register_buffer("a", torch.randn(4, H * 3, generator=g) * 0.3)
        self.register_buffer("b", torch.randn(4, H * 4, generator=g) * 0.3)
        self.register_buffer("c", torch.randn(4, H * 3, generator=g) * 0.2)

    def forward(self, rotations: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = rotations[:, self.driver, :]
        N, H = x.shape[0], self.rt.shape[0]
        t = self.rt + (x @ self.a).reshape(N, H, 3)
        q = self.rq + (x @ self.b).reshape(N, H, 4)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        s = self.rs * torch.exp((x @ self.c).reshape(N, H, 3))
        return t, q, s


def _zero_helper_onnx(path: Path, J: int) -> None:
    """A controller for ``H = 0`` built by hand (torch's exporter cannot trace zero-size outputs)."""
    import onnx
    from onnx import TensorProto, helper

    inits = [helper.make_tensor("zeros", TensorProto.INT64, [2], [0, 0]),
             helper.make_tensor("axes", TensorProto.INT64, [2], [1, 2])]  # fmt: skip
    nodes, outs = [], []
    for name, c in zip(OUTPUTS, (3, 4, 3), strict=True):
        inits.append(helper.make_tensor(f"ends_{name}", TensorProto.INT64, [2], [0, c]))
        nodes.append(helper.make_node("Slice", ["rotations", "zeros", f"ends_{name}", "axes"], [name]))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, ["N", 0, c]))
    inp = helper.make_tensor_value_info("rotations", TensorProto.FLOAT, ["N", J, 4])
    model = helper.make_model(
        helper.make_graph(nodes, "zero_helpers", [inp], outs, initializer=inits),
        opset_imports=[helper.make_opsetid("", 17)],
    )
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def export_tiny(module: nn.Module, path: Path) -> None:
    """``export_onnx`` for :func:`write_export`: torch's exporter, or the hand-built H = 0 model."""
    J = module.num_joints
    if module.rt.shape[0] == 0:
        _zero_helper_onnx(Path(path), J)
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (torch.randn(2, J, 4),),
            str(path),
            input_names=["rotations"],
            output_names=OUTPUTS,
            dynamic_axes={k: {0: "N"} for k in ["rotations", *OUTPUTS]},
            dynamo=False,
        )


def make_clip(rig: ConvertedRig, T: int = 5, seed: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    J, H = rig.skeleton.num_joints, rig.num_helpers
    return {
        "times": torch.linspace(0.0, 1.0, T),
        "rotations": random_quat(T, J, generator=g),
        "helper_translation": torch.randn(T, H, 3, generator=g) * 0.1,
        "helper_rotation": random_quat(T, H, generator=g),
        "helper_scale": torch.exp(torch.randn(T, H, 3, generator=g) * 0.1),
    }


def minimal(Q: int = 3, V: int = 4, J: int = 2) -> dict[str, np.ndarray]:
    g = torch.Generator().manual_seed(0)
    return {
        "rest_vertices": np.random.default_rng(0).normal(size=(V, 3)),
        "faces": np.array([[0, 1, 2], [0, 2, 3]]),
        "joint_names": np.array(["a", "b"][:J]),
        "parents": np.array([-1, 0][:J]),
        "rest_translations": np.zeros((J, 3)),
        "rest_rotations": np.tile([0.0, 0.0, 0.0, 1.0], (J, 1)),
        "poses": axis_angle_to_quat(torch.randn(Q, J, 3, generator=g), torch.rand(Q, J, generator=g)).numpy(),
        "vertices": np.random.default_rng(1).normal(size=(Q, V, 3)),
    }
