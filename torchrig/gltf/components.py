"""glTF 2.0 component types and accessor types (spec section 3.6.2 "Accessors"), as tables."""

from __future__ import annotations

import numpy as np

from torchrig.errors import InputError

__all__ = [
    "BYTE", "UBYTE", "SHORT", "USHORT", "UINT", "FLOAT", "COMPONENTS", "NUM_COMPONENTS", "NORMALIZED_DIVISOR",
    "ARRAY_BUFFER", "ELEMENT_ARRAY_BUFFER", "component_type_of", "component_name",
]  # fmt: skip

BYTE, UBYTE, SHORT, USHORT, UINT, FLOAT = 5120, 5121, 5122, 5123, 5125, 5126
#: componentType -> (little-endian numpy dtype, spec name)
COMPONENTS = {
    BYTE: ("<i1", "BYTE"),
    UBYTE: ("<u1", "UNSIGNED_BYTE"),
    SHORT: ("<i2", "SHORT"),
    USHORT: ("<u2", "UNSIGNED_SHORT"),
    UINT: ("<u4", "UNSIGNED_INT"),
    FLOAT: ("<f4", "FLOAT"),
}
#: accessor type -> number of components
NUM_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
#: divisor of a normalized integer component (spec "Animations" / "Accessors"): ``max(c / d, -1)``
NORMALIZED_DIVISOR = {BYTE: 127.0, UBYTE: 255.0, SHORT: 32767.0, USHORT: 65535.0}
#: bufferView targets
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963


def component_type_of(dtype: np.dtype | type) -> int:
    """The componentType of a numpy dtype (``uint8`` -> ``UNSIGNED_BYTE``, ...); ValueError if glTF has none."""
    kind = np.dtype(dtype).newbyteorder("<").str
    for ctype, (name, _) in COMPONENTS.items():
        if np.dtype(name).str == kind:
            return ctype
    raise InputError(f"glTF has no componentType for dtype {np.dtype(dtype)}")


def component_name(ctype: object) -> str:
    """Spec name of a componentType (``repr`` of an unknown value)."""
    return COMPONENTS[ctype][1] if ctype in COMPONENTS else repr(ctype)
