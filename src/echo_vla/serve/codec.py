"""msgpack with NumPy arrays: the wire format of openpi's websocket policy protocol.

An ndarray travels as ``{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": [ints]}`` and a NumPy
scalar as ``{b"__npgeneric__": True, b"data": python scalar, b"dtype": str}``. Only plain numeric dtypes
(bool, signed/unsigned integers, floats) are accepted in either direction: object, void and structured dtypes
are rejected because they are how pickle-style payloads sneak into array codecs. Decoding checks every array
header (dtype string, shape, byte count) before it touches the data, and reports the first problem as a
:class:`ProtocolError` naming the key path.
"""

from __future__ import annotations

import math
import re
from typing import Any

import msgpack
import numpy as np

__all__ = ["ProtocolError", "pack", "unpack", "MAX_NDIM"]

MAX_NDIM = 8
# Byte order, then one of bool/int/uint/float, then the item size: "<f4", "|u1", "?", "=i8" ...
_DTYPE_RE = re.compile(r"^[<>|=]?(?:\?|b1|[iu][1248]|f[248])$")
_ARRAY_KEY = b"__ndarray__"
_SCALAR_KEY = b"__npgeneric__"


class ProtocolError(ValueError):
    """A message that does not follow the wire format; its text is sent back to the client."""


def _check_dtype(dtype: Any) -> np.dtype:
    if isinstance(dtype, bytes):
        dtype = dtype.decode("ascii", errors="replace")
    if not isinstance(dtype, str) or not _DTYPE_RE.match(dtype):
        raise ProtocolError(
            f"unsupported array dtype {dtype!r}: only bool, int8-64, uint8-64 and float16-64 are accepted"
        )
    return np.dtype(dtype)


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "biuf":
            raise ValueError(f"cannot send an array of dtype {obj.dtype}: only bool/int/uint/float arrays")
        return {_ARRAY_KEY: True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in "biuf":
            raise ValueError(f"cannot send a scalar of dtype {obj.dtype}: only bool/int/uint/float scalars")
        return {_SCALAR_KEY: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} in a message")


def pack(obj: Any) -> bytes:
    """Encode ``obj`` (dicts, lists, str, numbers, bytes, NumPy arrays and scalars) as msgpack bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _decode_array(obj: dict) -> np.ndarray:
    dtype = _check_dtype(obj.get(b"dtype"))
    shape = obj.get(b"shape")
    data = obj.get(b"data")
    if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM:
        raise ProtocolError(f"array shape must be a list of at most {MAX_NDIM} integers, got {shape!r}")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ProtocolError(f"array shape must hold non-negative integers, got {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError(f"array data must be bytes, got {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise ProtocolError(
            f"array data has {len(data)} bytes but dtype {dtype.str} with shape {list(shape)} needs {expected}"
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    # Hand the policy native byte order so that torch.from_numpy and friends accept it.
    return arr.astype(dtype.newbyteorder("="), copy=False) if not dtype.isnative else arr


def _decode_scalar(obj: dict) -> np.generic:
    dtype = _check_dtype(obj.get(b"dtype"))
    data = obj.get(b"data")
    if isinstance(data, bytes) or not isinstance(data, (bool, int, float)):
        raise ProtocolError(f"scalar data must be a number, got {type(data).__name__}")
    try:
        return dtype.type(data)
    except (OverflowError, ValueError) as exc:
        raise ProtocolError(f"scalar {data!r} does not fit dtype {dtype.str}: {exc}") from None


def _object_hook(obj: dict) -> Any:
    if _ARRAY_KEY in obj or _ARRAY_KEY.decode() in obj:
        return _decode_array(_bytes_keys(obj))
    if _SCALAR_KEY in obj or _SCALAR_KEY.decode() in obj:
        return _decode_scalar(_bytes_keys(obj))
    return obj


def _bytes_keys(obj: dict) -> dict:
    # openpi packs the header keys as msgpack bin; clients in other languages often send them as str.
    return {k.encode() if isinstance(k, str) else k: v for k, v in obj.items()}


def unpack(data: bytes) -> Any:
    """Decode one message; raises :class:`ProtocolError` for anything that is not well-formed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected a binary msgpack frame, got {type(data).__name__}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_object_hook, raw=False, strict_map_key=True)
    except ProtocolError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        detail = str(exc) or "bytes are not valid msgpack"
        raise ProtocolError(f"malformed msgpack: {type(exc).__name__}: {detail}") from None
