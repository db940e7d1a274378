"""torchrig.gltf.writer: the buffer builder's alignment and accessors, and the GLB container layout."""

import struct

import numpy as np
import pygltflib
import pytest

from torchrig.gltf.components import ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER, FLOAT, UBYTE, USHORT
from torchrig.gltf.reader import split_glb
from torchrig.gltf.writer import BufferBuilder, glb_bytes


def test_views_are_4_byte_aligned_and_hold_their_bytes():
    b = BufferBuilder()
    datas = [b"abc", b"defgh", b"", b"ijklmnop", b"q"]
    idx = [b.view(d, target=ARRAY_BUFFER if i % 2 else None) for i, d in enumerate(datas)]
    assert idx == list(range(5))
    for v, d in zip(b.views, datas, strict=True):
        assert v.byteOffset % 4 == 0 and v.byteLength == len(d) and v.buffer == 0
        assert bytes(b.blob[v.byteOffset : v.byteOffset + v.byteLength]) == d
    assert [v.target for v in b.views] == [None, ARRAY_BUFFER, None, ARRAY_BUFFER, None]
    # consecutive views do not overlap, padding is zeros
    ends = [v.byteOffset + v.byteLength for v in b.views]
    assert all(e <= v.byteOffset for e, v in zip(ends, b.views[1:], strict=False))
    assert bytes(b.blob[3:4]) == b"\0"
    buf = b.buffer()
    assert buf.uri is None and buf.byteLength % 4 == 0 and buf.byteLength >= len(b.blob)


def test_accessors_record_type_count_and_exact_min_max():
    b = BufferBuilder()
    pos = np.array([[0.1, -2.0, 3.0], [1.0 / 3.0, 5.0, -7.25]], dtype=np.float32)
    i = b.accessor(pos, "VEC3", target=ARRAY_BUFFER, minmax=True)
    j = b.accessor(np.array([0, 1, 2, 2, 1, 0], dtype=np.uint16), "SCALAR", target=ELEMENT_ARRAY_BUFFER)
    k = b.accessor(np.array([[1, 2, 3, 4]], dtype=np.uint8), "VEC4")
    a, c, e = b.accessors[i], b.accessors[j], b.accessors[k]
    assert (a.componentType, a.count, a.type, a.byteOffset) == (FLOAT, 2, "VEC3", 0)
    assert (c.componentType, c.count, e.componentType) == (USHORT, 6, UBYTE)
    assert a.min == [float(x) for x in pos.min(0)] and a.max == [float(x) for x in pos.max(0)]
    assert np.float32(a.min[1]) == pos[0, 1] and not c.min and not c.max  # min/max only when asked
    assert b.views[a.bufferView].target == ARRAY_BUFFER and b.views[c.bufferView].target == ELEMENT_ARRAY_BUFFER
    v = b.views[a.bufferView]
    np.testing.assert_array_equal(np.frombuffer(bytes(b.blob[v.byteOffset : v.byteOffset + v.byteLength]), "<f4"),
                                  pos.reshape(-1))  # fmt: skip


def test_big_endian_and_non_contiguous_arrays_are_stored_little_endian():
    b = BufferBuilder()
    x = np.arange(12, dtype=">f4").reshape(3, 4)[:, ::2]  # big-endian, strided
    i = b.accessor(x, "VEC2")
    v = b.views[b.accessors[i].bufferView]
    np.testing.assert_array_equal(np.frombuffer(bytes(b.blob[v.byteOffset : v.byteOffset + v.byteLength]), "<f4"),
                                  x.astype("<f4").reshape(-1))  # fmt: skip
    with pytest.raises(ValueError, match="float64"):
        b.accessor(np.zeros((2, 3)), "VEC3")


def test_glb_layout_header_chunks_and_padding():
    js, binary = b'{"asset":{"version":"2.0"}}', b"\x01\x02\x03\x04\x05"
    data = glb_bytes(js, binary)
    assert len(data) % 4 == 0
    magic, version, total = struct.unpack_from("<4sII", data)
    assert (magic, version, total) == (b"glTF", 2, len(data))
    jlen, jtype = struct.unpack_from("<I4s", data, 12)
    assert jtype == b"JSON" and jlen % 4 == 0 and data[20 : 20 + jlen] == js + b" " * (jlen - len(js))
    blen, btype = struct.unpack_from("<I4s", data, 20 + jlen)
    assert btype == b"BIN\0" and blen == 8 and data[28 + jlen :] == binary + b"\0\0\0"
    text, back = split_glb(data)
    assert text.rstrip(b" ") == js and back.rstrip(b"\0") == binary


def test_a_written_glb_loads_in_pygltflib():
    b = BufferBuilder()
    b.accessor(np.eye(4, dtype=np.float32).reshape(1, 16), "MAT4")
    doc = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0"), accessors=b.accessors, bufferViews=b.views,
                          buffers=[b.buffer()])  # fmt: skip
    data = glb_bytes(doc.gltf_to_json().encode(), bytes(b.blob))
    loaded = pygltflib.GLTF2.load_from_bytes(data)
    assert loaded.accessors[0].type == "MAT4" and loaded.buffers[0].byteLength == 64
    assert loaded.binary_blob()[:64] == np.eye(4, dtype="<f4").tobytes()
