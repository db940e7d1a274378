"""Write glTF binary data, torch-free: one buffer of 4-byte-aligned bufferViews and accessors, GLB chunks."""

from __future__ import annotations

import struct

import numpy as np
import pygltflib

from torchrig.gltf.components import component_type_of

__all__ = ["BufferBuilder", "glb_bytes"]


class BufferBuilder:
    """Accumulates one binary buffer, its bufferViews and accessors (every view 4-byte aligned)."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.views: list[pygltflib.BufferView] = []
        self.accessors: list[pygltflib.Accessor] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        """Append ``data`` as a new bufferView (after padding to 4 bytes); return its index."""
        self.blob.extend(b"\0" * (-len(self.blob) % 4))
        self.views.append(
            pygltflib.BufferView(buffer=0, byteOffset=len(self.blob), byteLength=len(data), target=target)
        )
        self.blob.extend(data)
        return len(self.views) - 1

    def accessor(self, array: np.ndarray, type_: str, target: int | None = None, minmax: bool = False) -> int:
        """Append ``array (count, ...)`` (uint8/uint16/uint32/float32) as an accessor of ``type_``; return its index.

        ``minmax`` writes ``min``/``max`` as the stored values themselves (float32 -> Python float is exact).
        """
        ctype = component_type_of(array.dtype)
        array = np.ascontiguousarray(array)
        acc = pygltflib.Accessor(
            bufferView=self.view(array.astype(array.dtype.newbyteorder("<")).tobytes(), target),
            byteOffset=0,
            componentType=ctype,
            count=int(array.shape[0]),
            type=type_,
        )
        if minmax:
            flat = array.reshape(array.shape[0], -1)
            acc.min = [float(x) for x in flat.min(0)]
            acc.max = [float(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def buffer(self) -> pygltflib.Buffer:
        """The buffer entry (no uri: the GLB BIN chunk), its length padded to 4."""
        return pygltflib.Buffer(byteLength=len(self.blob) + (-len(self.blob) % 4))


def glb_bytes(json_chunk: bytes, bin_chunk: bytes) -> bytes:
    """GLB container: 12-byte header, JSON chunk (space-padded), BIN chunk (zero-padded), all 4-aligned."""
    json_chunk += b" " * (-len(json_chunk) % 4)
    bin_chunk += b"\0" * (-len(bin_chunk) % 4)
    total = 12 + 8 + len(json_chunk) + 8 + len(bin_chunk)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<I4s", len(json_chunk), b"JSON"),
            json_chunk,
            struct.pack("<I4s", len(bin_chunk), b"BIN\0"),
            bin_chunk,
        ]
    )
