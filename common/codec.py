"""Wire codec of the bus: msgpack for structure, raw little-endian buffers for arrays. No pickle anywhere.

A value is any nesting of dicts (string keys), lists/tuples, None, bool, int, float, str, bytes, numpy arrays
and torch tensors. Each array or tensor leaf becomes a msgpack extension (type `ND_EXT`) whose data is a small
msgpack header `[dtype, shape]` followed by the raw little-endian element bytes, so a 1 MB tensor costs one copy
each way and no per-element work. Decoding returns numpy arrays by default, torch tensors with
`tensors="torch"`; decoded arrays are writable and own their memory.

Schema validation of messages lives in `common.protocol`; this module only raises `ProtocolError` for bytes that
are not a well-formed encoding.
"""

from __future__ import annotations

import struct
from typing import Any

import msgpack
import numpy as np

ND_EXT = 1
"""msgpack extension type code of an array leaf."""

_DTYPES = frozenset(
    ["bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64"]
)
"""Element types that may cross the bus (no object, string or structured dtypes)."""

_HDR = struct.Struct("<H")


class ProtocolError(ValueError):
    """Bytes from a peer that are not a valid message: bad msgpack, unknown type, wrong version, missing or
    mistyped field. The message says which and where."""


def _torch():
    import torch

    return torch


def _array_leaf(a: np.ndarray) -> msgpack.ExtType:
    name = a.dtype.name
    if name not in _DTYPES:
        raise ProtocolError(f"dtype {a.dtype} cannot be encoded (allowed: {sorted(_DTYPES)})")
    a = np.asarray(a).astype(a.dtype.newbyteorder("<"), order="C", copy=False)  # keeps 0-d shape
    head = msgpack.packb([name, list(a.shape)])
    return msgpack.ExtType(ND_EXT, _HDR.pack(len(head)) + head + a.tobytes())


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        return _array_leaf(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    mod = type(obj).__module__
    if mod.startswith("torch"):
        torch = _torch()
        if isinstance(obj, torch.Tensor):
            return _array_leaf(obj.detach().cpu().contiguous().numpy())
    raise ProtocolError(f"cannot encode object of type {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """Encode a value (see module docstring) to bytes."""
    try:
        return msgpack.packb(obj, default=_default, use_bin_type=True, strict_types=False)
    except ProtocolError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"cannot encode: {e}") from e


def _decode_leaf(data: bytes) -> np.ndarray:
    if len(data) < _HDR.size:
        raise ProtocolError("array leaf shorter than its header")
    (n,) = _HDR.unpack_from(data)
    try:
        name, shape = msgpack.unpackb(data[_HDR.size : _HDR.size + n], use_list=True)
    except Exception as e:
        raise ProtocolError(f"array leaf header is not msgpack: {e}") from e
    if name not in _DTYPES or not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ProtocolError(f"bad array leaf header {name!r} {shape!r}")
    dtype = np.dtype(name).newbyteorder("<")
    body = memoryview(data)[_HDR.size + n :]
    count = int(np.prod(shape, dtype=np.int64))
    if len(body) != count * dtype.itemsize:
        raise ProtocolError(f"array leaf {name}{tuple(shape)} needs {count * dtype.itemsize} bytes, has {len(body)}")
    out = np.frombuffer(body, dtype=dtype).reshape(tuple(shape)).astype(dtype.newbyteorder("="), copy=True)
    return out


def _ext_hook(code: int, data: bytes):
    if code != ND_EXT:
        raise ProtocolError(f"unknown msgpack extension type {code}")
    return _decode_leaf(data)


def _to_torch(obj: Any):
    if isinstance(obj, np.ndarray):
        return _torch().from_numpy(obj)
    if isinstance(obj, dict):
        return {k: _to_torch(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_torch(v) for v in obj]
    return obj


def unpackb(buf: bytes | bytearray | memoryview, tensors: str = "numpy") -> Any:
    """Decode bytes from `packb`. tensors: "numpy" (default) or "torch" for the array leaves.

    Raises ProtocolError for anything that is not a complete, well-formed encoding.
    """
    if tensors not in ("numpy", "torch"):
        raise ValueError(f"tensors must be 'numpy' or 'torch', not {tensors!r}")
    try:
        obj = msgpack.unpackb(bytes(buf), ext_hook=_ext_hook, raw=False, strict_map_key=True, use_list=True)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, UnpackValueError, ...)
        raise ProtocolError(f"payload is not valid msgpack: {type(e).__name__}: {e}") from e
    return _to_torch(obj) if tensors == "torch" else obj


def to_torch(obj: Any) -> Any:
    """Replace every numpy array of a decoded value by a torch tensor sharing its memory."""
    return _to_torch(obj)


def to_numpy(obj: Any) -> Any:
    """Replace every torch tensor of a value by a numpy array (zero-copy for contiguous CPU tensors)."""
    if isinstance(obj, dict):
        return {k: to_numpy(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_numpy(v) for v in obj]
    if type(obj).__module__.startswith("torch"):
        torch = _torch()
        if isinstance(obj, torch.Tensor):
            return obj.detach().cpu().numpy()
    return obj
