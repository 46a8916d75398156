"""msgpack with NumPy arrays: the wire format of openpi's websocket policy protocol.

An ndarray travels as ``{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": [ints]}`` and a NumPy
scalar as ``{b"__npgeneric__": True, b"data": python scalar, b"dtype": str}``. Only plain numeric dtypes
(bool, signed/unsigned integers, floats) are accepted in either direction: object, void and structured dtypes
are rejected because they are how pickle-style payloads sneak into array codecs. Decoding checks every array
header (dtype string, shape, byte count) before it touches the data, and reports the first problem as a
:class:`ProtocolError` naming the key path.

Before msgpack builds a single object, :func:`scan` walks the frame's type bytes and refuses a frame whose
containers declare more elements than the frame could hold, that holds more than ``MAX_ITEMS`` elements in
all, nests deeper than ``MAX_DEPTH``, or uses msgpack extension types. One hostile frame of millions of empty
maps therefore costs a bounded walk (at most ``MAX_ITEMS`` steps), never millions of Python objects.
"""

from __future__ import annotations

import math
import re
from typing import Any

import msgpack
import numpy as np

__all__ = ["ProtocolError", "pack", "unpack", "scan", "MAX_NDIM", "MAX_DEPTH", "MAX_ITEMS", "MAX_STR_BYTES"]

MAX_NDIM = 8
# An openpi observation is a map of a few keys whose arrays are 4-key maps with a short shape list: about
# 30 msgpack elements and depth 3. These bounds leave ample room for extra keys while keeping the decode of
# any frame small.
MAX_DEPTH = 16
MAX_ITEMS = 10_000
MAX_STR_BYTES = 1 << 16  # text (prompts are at most 2000 characters); binary array data is bounded by the frame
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


# Type byte -> (bytes of length/count field, kind) for the variable-size formats; see the msgpack spec.
_VAR = {0xC4: (1, "bin"), 0xC5: (2, "bin"), 0xC6: (4, "bin"), 0xD9: (1, "str"), 0xDA: (2, "str"),
        0xDB: (4, "str"), 0xDC: (2, "array"), 0xDD: (4, "array"), 0xDE: (2, "map"), 0xDF: (4, "map")}
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1,
          0xD1: 2, 0xD2: 4, 0xD3: 8}
_EXT = frozenset((0xC7, 0xC8, 0xC9, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8))


def scan(data: bytes, max_items: int = MAX_ITEMS, max_depth: int = MAX_DEPTH,
         max_str_bytes: int = MAX_STR_BYTES) -> int:
    """Walk a frame's msgpack headers without building objects; returns its element count.

    Raises :class:`ProtocolError` for a frame that is truncated, declares a container or string longer than
    the bytes left, holds more than ``max_items`` elements, nests deeper than ``max_depth`` or carries an
    extension type. Binary and string payloads are skipped by their length, so the cost is one step per
    element, bounded by ``max_items``.
    """
    n, pos, items = len(data), 0, 0
    pending = [1]  # elements still to read at each open nesting level (the frame holds one object)
    while pending:
        if pending[-1] == 0:
            pending.pop()
            continue
        pending[-1] -= 1
        if pos >= n:
            raise ProtocolError("malformed msgpack: the frame ends in the middle of an object")
        items += 1
        if items > max_items:
            raise ProtocolError(f"message holds more than {max_items} msgpack elements (the limit)")
        b = data[pos]
        pos += 1
        if b <= 0x7F or b >= 0xE0:  # fixints
            continue
        count = -1
        if b <= 0x8F:
            kind, count = "map", b & 0x0F
        elif b <= 0x9F:
            kind, count = "array", b & 0x0F
        elif b <= 0xBF:
            kind, count = "str", b & 0x1F
        elif b in _FIXED:
            pos += _FIXED[b]
            continue
        elif b in _VAR:
            width, kind = _VAR[b]
            if pos + width > n:
                raise ProtocolError("malformed msgpack: the frame ends in the middle of a header")
            count = int.from_bytes(data[pos:pos + width], "big")
            pos += width
        elif b in _EXT:
            raise ProtocolError("msgpack extension types are not accepted")
        else:
            raise ProtocolError(f"malformed msgpack: invalid type byte {b:#04x}")
        if kind in ("str", "bin"):
            if kind == "str" and count > max_str_bytes:
                raise ProtocolError(f"a string of {count} bytes exceeds the limit of {max_str_bytes}")
            if pos + count > n:
                raise ProtocolError(f"malformed msgpack: a msgpack {kind} declares {count} bytes, {n - pos} are left")
            pos += count
            continue
        elements = 2 * count if kind == "map" else count
        # every element takes at least one byte: a count beyond the bytes left is a lie, refused unread
        if elements > n - pos:
            raise ProtocolError(f"malformed msgpack: a msgpack {kind} declares {count} elements but only {n - pos} "
                                "bytes are left")
        if items + elements > max_items:
            raise ProtocolError(f"message holds more than {max_items} msgpack elements (the limit): "
                                f"{'an' if kind == 'array' else 'a'} {kind} of {count} elements at byte {pos} brings it to {items + elements}")
        if elements:
            if len(pending) > max_depth:  # pending[0] is the frame itself, not a container
                raise ProtocolError(f"message nests containers deeper than {max_depth} levels")
            pending.append(elements)
    return items


def unpack(data: bytes, max_items: int = MAX_ITEMS, max_depth: int = MAX_DEPTH) -> Any:
    """Decode one message; raises :class:`ProtocolError` for anything that is not well-formed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"expected a binary msgpack frame, got {type(data).__name__}")
    data = bytes(data)
    scan(data, max_items=max_items, max_depth=max_depth)
    try:
        # the scan already bounded everything; msgpack's own limits are a second fence
        return msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=True,
                               max_str_len=MAX_STR_BYTES, max_bin_len=len(data), max_array_len=max_items,
                               max_map_len=max_items, max_ext_len=0)
    except ProtocolError:
        raise
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        detail = str(exc) or "bytes are not valid msgpack"
        raise ProtocolError(f"malformed msgpack: {type(exc).__name__}: {detail}") from None
