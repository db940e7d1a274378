"""Readers of source rigs: skinned glTF assets and baked ``.npz`` samples.

``import torchrig`` does not import this package (it pulls in pygltflib).
"""

from torchrig.io.gltf import GltfError, GltfSource, load_gltf, make_deformer, read_gltf
from torchrig.io.npz import NpzError, load_baked, save_baked

__all__ = [
    "GltfError",
    "GltfSource",
    "read_gltf",
    "load_gltf",
    "make_deformer",
    "NpzError",
    "load_baked",
    "save_baked",
]
