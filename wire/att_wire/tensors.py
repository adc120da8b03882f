"""Typed tensors on the wire: {dtype, shape, raw bytes} <-> numpy, with validation that names the field.

No pickle: a tensor is its dtype enum, its shape and exactly prod(shape) * itemsize little-endian bytes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from att_wire.pb import tensor_pb2

_TO_NUMPY: dict[int, np.dtype] = {
    tensor_pb2.DTYPE_UINT8: np.dtype("<u1"),
    tensor_pb2.DTYPE_INT8: np.dtype("<i1"),
    tensor_pb2.DTYPE_INT32: np.dtype("<i4"),
    tensor_pb2.DTYPE_INT64: np.dtype("<i8"),
    tensor_pb2.DTYPE_FLOAT16: np.dtype("<f2"),
    tensor_pb2.DTYPE_FLOAT32: np.dtype("<f4"),
    tensor_pb2.DTYPE_FLOAT64: np.dtype("<f8"),
    tensor_pb2.DTYPE_BOOL: np.dtype("?"),
}
_FROM_NUMPY: dict[str, int] = {dt.str.lstrip("<|"): code for code, dt in _TO_NUMPY.items()}
_FROM_DTYPE: dict[np.dtype, int] = {dt: code for code, dt in _TO_NUMPY.items() if dt.byteorder != ">"}

# A tensor larger than this is refused before any allocation (the gRPC message limit also applies).
MAX_TENSOR_BYTES = 256 * 1024 * 1024


class TensorError(ValueError):
    """A tensor on the wire is malformed. ``field`` names where it was found."""

    def __init__(self, field: str, problem: str):
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


def to_proto(array: np.ndarray, out: tensor_pb2.Tensor | None = None) -> tensor_pb2.Tensor:
    """Encodes a numpy array as a typed Tensor (copying into C order, little-endian)."""
    arr = np.asarray(array)
    code = _FROM_DTYPE.get(arr.dtype)  # native little-endian dtypes: one lookup
    if code is None:
        key = arr.dtype.str.lstrip("<>|=")
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        code = _FROM_NUMPY.get(key)
        if code is None:
            raise TypeError(f"dtype {arr.dtype} cannot travel as a Tensor")
    msg = out if out is not None else tensor_pb2.Tensor()
    msg.dtype = code  # type: ignore[assignment]
    if msg.shape:
        del msg.shape[:]
    msg.shape.extend(arr.shape)
    msg.data = arr.tobytes()  # tobytes() is C order whatever the array's layout
    return msg


_ALLOWED_CACHE: dict[object, tuple[np.dtype, ...]] = {}


def _allowed_dtypes(dtype: np.dtype | str | Sequence[np.dtype | str]) -> tuple[np.dtype, ...]:
    """The numpy dtypes a ``dtype=`` argument allows; resolved once per distinct argument (it is called per
    tensor on every hop)."""
    key = tuple(dtype) if isinstance(dtype, list) else dtype
    allowed = _ALLOWED_CACHE.get(key)  # type: ignore[arg-type]
    if allowed is None:
        wanted: Sequence[np.dtype | str] = dtype if isinstance(dtype, (list, tuple)) else [dtype]  # type: ignore[list-item]
        allowed = tuple(np.dtype(d) for d in wanted)
        if len(_ALLOWED_CACHE) < 256:
            _ALLOWED_CACHE[key] = allowed  # type: ignore[index]
    return allowed


def from_proto(
    msg: tensor_pb2.Tensor,
    field: str,
    *,
    dtype: np.dtype | str | Sequence[np.dtype | str] | None = None,
    ndim: int | None = None,
    shape: Sequence[int | None] | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Decodes and validates a Tensor. Raises TensorError naming ``field`` on any mismatch.

    ``shape`` entries that are None match any size. ``finite`` rejects NaN and Inf in float tensors.
    The returned array is a read-only view of the message bytes; copy it before writing.
    """
    np_dtype = _TO_NUMPY.get(msg.dtype)
    if np_dtype is None:
        name = tensor_pb2.DType.Name(msg.dtype) if msg.dtype in tensor_pb2.DType.values() else str(msg.dtype)
        raise TensorError(field, f"unsupported dtype {name}")
    if dtype is not None:
        allowed = _allowed_dtypes(dtype)
        if np_dtype not in allowed:
            raise TensorError(field, f"dtype must be {' or '.join(str(a) for a in allowed)}, got {np_dtype}")
    dims = list(msg.shape)
    if dims and min(dims) < 0:
        raise TensorError(field, f"negative dimension in shape {dims}")
    if ndim is not None and len(dims) != ndim:
        raise TensorError(field, f"expected {ndim} dimensions, got shape {dims}")
    if shape is not None:
        if len(dims) != len(shape) or any(
            w is not None and w != d for w, d in zip(shape, dims, strict=False)
        ):
            want = ", ".join("*" if w is None else str(w) for w in shape)
            raise TensorError(field, f"expected shape [{want}], got {dims}")
    expected = math.prod(dims) * np_dtype.itemsize
    if expected > MAX_TENSOR_BYTES:
        raise TensorError(field, f"tensor of {expected} bytes exceeds the {MAX_TENSOR_BYTES}-byte limit")
    data = msg.data  # one read: each read of a bytes field makes a new bytes object
    if len(data) != expected:
        raise TensorError(field, f"shape {dims} of {np_dtype} needs {expected} bytes, got {len(data)}")
    arr = np.frombuffer(data, dtype=np_dtype).reshape(dims)
    if finite and np_dtype.kind == "f" and not np.isfinite(arr).all():
        raise TensorError(field, "contains NaN or Inf")
    return arr
