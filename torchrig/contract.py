"""The exported rig's contract (docs/design.md section 4) in one place: names, dtypes, shapes, layout, keys.

Imported by the writers (:mod:`torchrig.export.onnx`, :mod:`torchrig.export.gltf`,
:mod:`torchrig.export.rig_json`), the export checks (:mod:`torchrig.export.bundle`) and the
readers (:mod:`torchrig.runtime`, :mod:`torchrig.rig_glb`). Pure Python: no numpy, no torch.

``controller.onnx`` (ONNX opset :data:`ONNX_OPSET`, one file, float32, dynamic batch ``N``):

- input :data:`ONNX_INPUT` ``(N, J, 4)``: local joint rotations, xyzw, skin joint order;
- outputs :data:`ONNX_OUTPUTS`: ``helper_translation (N, H, 3)``, ``helper_rotation (N, H, 4)``
  (unit xyzw), ``helper_scale (N, H, 3)`` (positive): each helper node's local TRS.

``rig.glb`` node layout (:func:`node_layout`): joints ``0 .. J-1``, helpers ``J .. J+H-1``, the
skeleton root node ``J+H`` (:data:`ROOT_NODE_NAME`), the ``M`` skinned mesh nodes ``J+H+1 .. J+H+M``
(one per source mesh, in the source's order, each with its primitives); one skin over the ``J + H``
bones whose ``extras[EXTRAS_KEY]`` holds :data:`SKIN_EXTRAS_KEYS`. :class:`MeshPart` is one mesh's
range of the concatenated vertex and face lists (the reader's, the writer's and the runtime's).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from torchrig.errors import InputError

__all__ = [
    "ONNX_OPSET",
    "ONNX_INPUT",
    "ONNX_OUTPUTS",
    "ONNX_DTYPE",
    "BATCH_DIM",
    "ONNX_INPUT_TAIL",
    "ONNX_OUTPUT_TAILS",
    "onnx_shapes",
    "check_onnx_io",
    "ONNX_METADATA_KEYS",
    "ROOT_NODE_NAME",
    "EXTRAS_KEY",
    "SKIN_EXTRAS_KEYS",
    "node_layout",
    "RIG_JSON_KEYS",
    "RIG_JSON_OPTIONAL_KEYS",
    "EXPORT_FILES",
    "MeshPart",
    "check_mesh_parts",
]

ONNX_OPSET = 18
ONNX_INPUT = "rotations"
ONNX_OUTPUTS = ("helper_translation", "helper_rotation", "helper_scale")
#: element type of every input and output (numpy name)
ONNX_DTYPE = "float32"
#: the symbolic batch dimension's name
BATCH_DIM = "N"
#: last dimension of the input (xyzw) and of each output (T, R xyzw, S)
ONNX_INPUT_TAIL = 4
ONNX_OUTPUT_TAILS = {"helper_translation": 3, "helper_rotation": 4, "helper_scale": 3}
#: ``metadata_props`` keys of controller.onnx (values: a version string, JSON lists of names)
ONNX_METADATA_KEYS = ("torchrig.version", "torchrig.joint_names", "torchrig.helper_names")

#: name of the node above the root joints (suffixed with ``_`` while it clashes with a bone name)
ROOT_NODE_NAME = "torchrig_root"
#: key of torchrig's own ``extras`` object on the skin
EXTRAS_KEY = "torchrig"
SKIN_EXTRAS_KEYS = ("num_joints", "num_helpers", "max_influences")

RIG_JSON_KEYS = (
    "joint_names", "helper_names", "helper_parents", "max_influences", "onnx", "units", "source",
    "torchrig_version", "warnings",
)  # fmt: skip
#: keys written only when they apply: ``meshes`` (the mesh names in order) with several meshes
RIG_JSON_OPTIONAL_KEYS = ("meshes",)
#: the files of an export directory, by role
EXPORT_FILES = {"glb": "rig.glb", "onnx": "controller.onnx", "json": "rig.json"}


def onnx_shapes(num_joints: int | None, num_helpers: int | None) -> dict[str, tuple]:
    """``{name: (N, J | H, c)}`` of the contract's input and outputs (``None`` for an unknown J or H)."""
    shapes = {ONNX_INPUT: (BATCH_DIM, num_joints, ONNX_INPUT_TAIL)}
    shapes.update({name: (BATCH_DIM, num_helpers, c) for name, c in ONNX_OUTPUT_TAILS.items()})
    return shapes


def check_onnx_io(
    inputs: Sequence[Mapping],
    outputs: Sequence[Mapping],
    num_joints: int | None = None,
    num_helpers: int | None = None,
) -> tuple[int | None, int | None]:
    """Check described inputs/outputs (``{"name", "dtype", "shape"}``, symbolic dims as strings or None)
    against the contract; return ``(J, H)`` as far as the shapes fix them.

    Args:
        inputs, outputs: descriptions of the model's graph inputs and outputs.
        num_joints, num_helpers: the expected ``J`` / ``H`` (``None``: any).

    Returns:
        ``(J, H)``: the expected values, else the fixed dims of the file (``None`` where symbolic).

    Raises:
        ValueError: a message stating the expected and the actual description (callers prefix the file).
    """
    names_in = [d["name"] for d in inputs]
    names_out = [d["name"] for d in outputs]
    if names_in != [ONNX_INPUT]:
        raise InputError(f"expected exactly one input {ONNX_INPUT!r}, got {names_in}")
    missing = [n for n in ONNX_OUTPUTS if n not in names_out]
    if missing:
        raise InputError(f"missing output(s) {missing}; expected {list(ONNX_OUTPUTS)}, got {names_out}")
    table = {d["name"]: d for d in [*inputs, *outputs]}
    found: dict[str, set[int]] = {"J": set(), "H": set()}
    for name, (_, count, tail) in onnx_shapes(num_joints, num_helpers).items():
        d = table[name]
        shape = list(d["shape"])
        letter = "J" if name == ONNX_INPUT else "H"
        ok = d["dtype"] == ONNX_DTYPE and len(shape) == 3 and not isinstance(shape[0], int)
        ok = ok and shape[2] == tail
        ok = ok and (count is None or not isinstance(shape[1], int) or shape[1] == count)
        if not ok:
            dims = f"({BATCH_DIM}, {letter if count is None else count}, {tail})"
            want = f"{ONNX_DTYPE} {dims} with a dynamic {BATCH_DIM}"
            raise InputError(f"{name!r} must be {want}, got {d['dtype']} {shape}")
        if isinstance(shape[1], int):
            found[letter].add(shape[1])
    if len(found["H"]) > 1:
        raise InputError(f"the outputs disagree on the helper count H: {sorted(found['H'])}")
    J = num_joints if num_joints is not None else next(iter(found["J"]), None)
    H = num_helpers if num_helpers is not None else next(iter(found["H"]), None)
    return J, H


def node_layout(num_joints: int, num_helpers: int, num_meshes: int = 1) -> dict[str, object]:
    """Node indices of an exported ``rig.glb``: ``{"joints": range, "helpers": range, "root": int, "mesh": int
    (the first mesh node), "meshes": range}``."""
    J, H, M = int(num_joints), int(num_helpers), int(num_meshes)
    return {"joints": range(0, J), "helpers": range(J, J + H), "root": J + H, "mesh": J + H + 1,
            "meshes": range(J + H + 1, J + H + 1 + M)}  # fmt: skip


@dataclass
class MeshPart:
    """One skinned mesh of a character: its range of the concatenated ``(V, 3)`` vertices and ``(F, 3)`` faces.

    Attributes:
        name: the mesh node's name (unique among the parts).
        mesh_name: the glTF mesh's name.
        vertex_offset, vertex_count: the part's vertices ``[vertex_offset, vertex_offset + vertex_count)``.
        face_offset, face_count: its faces, likewise; they index only the part's vertices.
        primitives: ``[(vertex_count, face_count)]`` of its primitives, consecutive within the part.
        transform: ``(4, 4)`` row-major rest global transform of the mesh node (nested lists).
        node: the node index in the file it was read from (-1 when not from a file).
    """

    name: str
    mesh_name: str
    vertex_offset: int
    vertex_count: int
    face_offset: int
    face_count: int
    primitives: list[tuple[int, int]] = field(default_factory=list)
    transform: list[list[float]] | None = None
    node: int = -1

    @property
    def vertices(self) -> slice:
        return slice(self.vertex_offset, self.vertex_offset + self.vertex_count)

    @property
    def faces(self) -> slice:
        return slice(self.face_offset, self.face_offset + self.face_count)


def check_mesh_parts(parts: Sequence[MeshPart], num_vertices: int, num_faces: int) -> None:
    """Raise a ValueError unless ``parts`` tile ``[0, V)`` and ``[0, F)`` in order, with unique names and
    primitives that tile each part."""
    v = f = 0
    names = [p.name for p in parts]
    if not parts or len(set(names)) != len(names):
        raise InputError(f"mesh parts: expected at least one part with unique names, got {names}")
    for p in parts:
        prim_v = sum(a for a, _ in p.primitives) if p.primitives else p.vertex_count
        prim_f = sum(b for _, b in p.primitives) if p.primitives else p.face_count
        if (p.vertex_offset, p.face_offset) != (v, f) or (prim_v, prim_f) != (p.vertex_count, p.face_count):
            raise InputError(
                f"mesh part {p.name!r}: expected vertices from {v} and faces from {f}, primitives summing to "
                f"({p.vertex_count}, {p.face_count}); got offsets ({p.vertex_offset}, {p.face_offset}), "
                f"primitives {p.primitives}"
            )
        v, f = v + p.vertex_count, f + p.face_count
    if (v, f) != (num_vertices, num_faces):
        raise InputError(f"mesh parts cover {v} vertices and {f} faces, the mesh has {num_vertices} and {num_faces}")
