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


_LITTLE = np.little_endian
_ENC_HEADS: dict = {}
"""(dtype, shape) → encoded leaf header (`_HDR` length + msgpack [dtype name, shape]); messages repeat a few."""
_DEC_HEADS: dict = {}
"""Leaf header bytes → (dtype, shape, body bytes), the validated inverse of `_ENC_HEADS`."""
_HEADS_MAX = 4096
"""Entries kept per cache: more distinct (dtype, shape) pairs than this are encoded/decoded uncached."""


def _array_leaf(a: np.ndarray) -> msgpack.ExtType:
    key = (a.dtype, a.shape)
    head = _ENC_HEADS.get(key)
    if head is None:
        name = a.dtype.name
        if name not in _DTYPES:
            raise ProtocolError(f"dtype {a.dtype} cannot be encoded (allowed: {sorted(_DTYPES)})")
        packed = msgpack.packb([name, list(a.shape)])
        head = _HDR.pack(len(packed)) + packed
        if len(_ENC_HEADS) < _HEADS_MAX:
            _ENC_HEADS[key] = head
    if not (a.flags.c_contiguous and (a.dtype.byteorder == "<" or (a.dtype.byteorder in "=|" and _LITTLE))):
        a = a.astype(a.dtype.newbyteorder("<"), order="C", copy=False)  # keeps 0-d shape
    return msgpack.ExtType(ND_EXT, head + a.tobytes())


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


def _leaf_header(data: bytes) -> tuple[np.dtype, tuple, int, int]:
    """(dtype, shape, header length, body length) of an array leaf, validated."""
    if len(data) < _HDR.size:
        raise ProtocolError("array leaf shorter than its header")
    (n,) = _HDR.unpack_from(data)
    end = _HDR.size + n
    hit = _DEC_HEADS.get(data[:end])
    if hit is not None:
        return hit[0], hit[1], end, hit[2]
    try:
        name, shape = msgpack.unpackb(data[_HDR.size:end], use_list=True)
    except Exception as e:
        raise ProtocolError(f"array leaf header is not msgpack: {e}") from e
    if name not in _DTYPES or not isinstance(shape, list) or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ProtocolError(f"bad array leaf header {name!r} {shape!r}")
    dtype, shape = np.dtype(name).newbyteorder("<"), tuple(shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(_DEC_HEADS) < _HEADS_MAX:
        _DEC_HEADS[bytes(data[:end])] = (dtype, shape, nbytes)
    return dtype, shape, end, nbytes


def _decode_leaf(data: bytes) -> np.ndarray:
    dtype, shape, start, nbytes = _leaf_header(data)
    if len(data) - start != nbytes:
        raise ProtocolError(f"array leaf {dtype.name}{shape} needs {nbytes} bytes, has {len(data) - start}")
    out = np.frombuffer(data, dtype=dtype, offset=start).reshape(shape)
    return out.astype(dtype.newbyteorder("="), copy=True)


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
