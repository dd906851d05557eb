"""The layout fingerprint of a ctypes struct, computed from its own fields.

iceoryx2 opens a service only for the same type name, size and alignment. vservo's type names
are `<name>.v<version>.<fingerprint>`, the fingerprint a 64-bit FNV-1a hash of the struct's
canonical description (docs/INTERFACE.md, "Type names"): computed here from `_fields_` and the
offsets ctypes gives them, never copied, so a struct edited to another layout gets another
name and is refused at open instead of misreading the daemons' bytes.
"""

import ctypes

_PRIMITIVES = {
    ctypes.c_uint8: "u8",
    ctypes.c_uint16: "u16",
    ctypes.c_uint32: "u32",
    ctypes.c_uint64: "u64",
    ctypes.c_int32: "i32",
    ctypes.c_int64: "i64",
    ctypes.c_float: "f32",
    ctypes.c_double: "f64",
}


def fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return h


def _type_text(t) -> str:
    dims = []
    while hasattr(t, "_length_"):
        dims.append(t._length_)
        t = t._type_
    if isinstance(t, type) and issubclass(t, WireStruct):
        base = t.type_name()
    elif t in _PRIMITIVES:
        base = _PRIMITIVES[t]
    else:
        raise TypeError(f"{t!r} is not a vservo wire type")
    return base + "".join(f"[{d}]" for d in dims)


class WireStruct(ctypes.Structure):
    """A vservo message: subclasses set `_vservo_name`, `_vservo_version` and `_fields_`."""

    _vservo_name = ""
    _vservo_version = 0

    @classmethod
    def canonical(cls) -> str:
        text = f"{ctypes.sizeof(cls)}/{ctypes.alignment(cls)}|"
        for name, t in cls._fields_:
            text += f"{name}:{_type_text(t)}@{getattr(cls, name).offset};"
        return text

    @classmethod
    def fingerprint(cls) -> int:
        return fnv1a64(cls.canonical().encode())

    @classmethod
    def type_name(cls) -> str:
        """What iceoryx2 compares (its Python binding calls this)."""
        return f"{cls._vservo_name}.v{cls._vservo_version}.{cls.fingerprint():016x}"
