"""torchrig.gltf.components: the componentType tables agree with the spec and with numpy."""

import numpy as np
import pytest

from torchrig.gltf.components import (
    BYTE,
    COMPONENTS,
    FLOAT,
    NORMALIZED_DIVISOR,
    NUM_COMPONENTS,
    SHORT,
    UBYTE,
    UINT,
    USHORT,
    component_name,
    component_type_of,
)


def test_the_tables_match_the_spec():
    assert (BYTE, UBYTE, SHORT, USHORT, UINT, FLOAT) == (5120, 5121, 5122, 5123, 5125, 5126)
    sizes = {BYTE: 1, UBYTE: 1, SHORT: 2, USHORT: 2, UINT: 4, FLOAT: 4}
    for ctype, (dtype, name) in COMPONENTS.items():
        assert np.dtype(dtype).itemsize == sizes[ctype] and dtype.startswith("<")
        assert component_name(ctype) == name
    assert NUM_COMPONENTS == {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
    for ctype, d in NORMALIZED_DIVISOR.items():  # the largest value of the integer type
        assert d == float(np.iinfo(np.dtype(COMPONENTS[ctype][0])).max)
    assert FLOAT not in NORMALIZED_DIVISOR and UINT not in NORMALIZED_DIVISOR


def test_component_type_of_every_dtype_and_byte_order():
    for ctype, (dtype, _) in COMPONENTS.items():
        assert component_type_of(np.dtype(dtype)) == ctype
        assert component_type_of(np.dtype(dtype).newbyteorder(">")) == ctype  # the order is the writer's job
    assert component_type_of(np.int8) == BYTE and component_type_of(np.int16) == SHORT
    for bad in (np.int32, np.int64, np.float16, np.float64, np.uint64, np.bool_):
        with pytest.raises(ValueError, match=f"glTF has no componentType for dtype {np.dtype(bad)}"):
            component_type_of(bad)


def test_component_name_of_an_unknown_value_is_its_repr():
    assert component_name(5124) == "5124" and component_name("FLOAT") == "'FLOAT'" and component_name(None) == "None"
