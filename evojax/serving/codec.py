"""msgpack with numpy arrays as raw bytes (no pickle): the msgpack protocol's wire format.

An ndarray is packed as msgpack ext type 42 whose payload is a msgpack array
[dtype str, shape list, C-order bytes]. Only plain numeric/bool dtypes are accepted (never object),
so decoding cannot execute code. numpy scalars pack as Python scalars.
"""

from __future__ import annotations

import msgpack
import numpy as np

EXT_NDARRAY = 42
ALLOWED_DTYPES = frozenset(
    [
        "bool",
        "uint8",
        "int8",
        "uint16",
        "int16",
        "uint32",
        "int32",
        "uint64",
        "int64",
        "float16",
        "float32",
        "float64",
        "bfloat16",
    ]
)


class CodecError(ValueError):
    """A message that is not valid msgpack-with-arrays."""


def _dtype_of(name: str) -> np.dtype:
    if name not in ALLOWED_DTYPES:
        raise CodecError(f"array dtype {name!r} not allowed (allowed: {sorted(ALLOWED_DTYPES)})")
    if name == "bfloat16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(name)


def _default(obj):
    if isinstance(obj, np.ndarray):
        name = obj.dtype.name
        _dtype_of(name)
        arr = np.ascontiguousarray(obj)
        return msgpack.ExtType(EXT_NDARRAY, msgpack.packb([name, list(arr.shape), arr.tobytes()]))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
    if code != EXT_NDARRAY:
        raise CodecError(f"unknown msgpack ext type {code}")
    try:
        name, shape, buf = msgpack.unpackb(data, raw=False)
        dt = _dtype_of(name)
        shape = tuple(int(s) for s in shape)
    except CodecError:
        raise
    except Exception as e:
        raise CodecError(f"malformed array payload: {e}") from e
    n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if any(s < 0 for s in shape) or len(buf) != n:
        raise CodecError(
            f"array payload has {len(buf)} bytes, dtype {name} shape {shape} needs {n}"
        )
    return np.frombuffer(buf, dt).reshape(shape)


def packb(obj) -> bytes:
    """Python/numpy tree -> msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpackb(data: bytes):
    """msgpack bytes -> tree (arrays read-only views of the message); raises CodecError."""
    try:
        return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except CodecError:
        raise
    except Exception as e:
        raise CodecError(f"not a valid msgpack message: {type(e).__name__}: {e}") from e
