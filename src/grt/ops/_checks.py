"""Argument helpers of the ``grt.ops`` wrappers, and the device value-check switch.

The C++ entry points validate the sampling ops (``csrc/checks.h``); the
wrappers use this module only for what C++ cannot do: turn numpy scalars and
Python lists / numpy arrays into the ints and tensors the schema takes, and
refuse other Python types with a :class:`TypeError` naming the argument.
The pure-PyTorch references and the layers of :mod:`grt.nn` use the
``check_*`` helpers for their own arguments.  Messages start with the
argument's name: :class:`TypeError` for a wrong Python type or tensor dtype,
:class:`ValueError` for a wrong rank, shape, device or value.

Offset values and other data-dependent checks (docs/ops.md)
-----------------------------------------------------------
Reading values needs them on the host, so they are checked only where that
is free: CPU tensors always; CUDA tensors only after
:func:`set_check_device_values` ``(True)`` or with ``GRT_CHECK_DEVICE_VALUES=1``
in the environment (one synchronisation per check), because the CUDA kernels
are memory safe for any offset values (every segment is clamped into range):
a bad CUDA offset can give a wrong answer but never an out-of-range access.
Under ``torch.compile`` tracing (fake tensors) value checks are skipped.  The
switch lives in the compiled library, so the C++ checks and these helpers
obey the same setting.
"""

from __future__ import annotations

import operator
from typing import Iterable, Optional, Sequence

import numpy as np
import torch

from grt import _C

__all__ = [
    "check_tensor",
    "check_offset",
    "check_int",
    "check_same_device",
    "as_offset",
    "check_offset_values",
    "values_checkable",
    "set_check_device_values",
    "is_tracing",
]


def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """The kernels' accumulation type (float64 for float64, else float32): the dtype of the attention's
    lse, segment_softmax's weights and layer_norm_gelu's statistics (the fake kernels' outputs)."""
    return torch.float64 if dtype == torch.float64 else torch.float32


INDEX_DTYPES = (torch.int32, torch.int64)


def set_check_device_values(enabled: bool) -> bool:
    """Globally enable (``True``) value checks on CUDA tensors; returns the previous setting."""
    return _C.set_check_device_values(bool(enabled))


try:  # private torch APIs, resolved once (these helpers run on every op call)
    from torch._guards import detect_fake_mode as _detect_fake_mode
    from torch._subclasses.fake_tensor import FakeTensor as _FakeTensor
except Exception:  # pragma: no cover - moved in some torch version
    _detect_fake_mode = None
    _FakeTensor = ()


def is_tracing() -> bool:
    """True while ``torch.compile`` / ``torch.export`` / a fake-tensor mode is tracing."""
    if torch.compiler.is_compiling():
        return True
    try:
        return _detect_fake_mode is not None and _detect_fake_mode() is not None
    except Exception:  # pragma: no cover
        return False


def _is_fake(t: torch.Tensor) -> bool:
    return t.device.type == "meta" or isinstance(t, _FakeTensor)


def values_checkable(t: torch.Tensor, check_values: Optional[bool] = None) -> bool:
    """Whether the values of ``t`` may be read on the host here.

    ``check_values=None`` means: yes for CPU tensors, for CUDA tensors only when
    :func:`set_check_device_values` / ``GRT_CHECK_DEVICE_VALUES=1`` asks for it;
    never while tracing.  ``True`` forces, ``False`` forbids it.
    """
    if check_values is False or _is_fake(t) or torch.compiler.is_compiling():
        return False
    if check_values:
        return True
    return t.device.type == "cpu" or _C.check_device_values()


def _same_device(a: torch.device, b: torch.device) -> bool:
    if a.type != b.type:
        return False
    if a.index is None or b.index is None:
        if a.index == b.index:
            return True
        current = torch.cuda.current_device() if a.type == "cuda" else 0
        return (a.index if a.index is not None else current) == (b.index if b.index is not None else current)
    return a.index == b.index


def check_tensor(
    name: str,
    t,
    ndim: Optional[int] = None,
    dtypes: Optional[Iterable[torch.dtype]] = None,
    device=None,
    shape: Optional[Sequence[Optional[int]]] = None,
) -> torch.Tensor:
    """Check that ``t`` is a tensor of rank ``ndim``, one of ``dtypes``, on ``device``.

    ``shape`` (same length as the rank) gives the required size of each
    dimension, ``None`` for any size.  ``device`` may be a ``torch.device``,
    a string or a tensor (whose device is used).
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if ndim is not None and t.dim() != ndim:
        raise ValueError(f"{name} must be a {ndim}-D tensor, got shape {tuple(t.shape)}")
    if dtypes is not None:
        dtypes = tuple(dtypes)
        if t.dtype not in dtypes:
            allowed = ", ".join(str(d).replace("torch.", "") for d in dtypes)
            raise TypeError(f"{name} must have dtype {allowed}; got {str(t.dtype).replace('torch.', '')}")
    if device is not None:
        want = device.device if isinstance(device, torch.Tensor) else torch.device(device)
        if not _same_device(t.device, want):
            raise ValueError(f"{name} is on {t.device} but must be on {want} (same device as the other inputs)")
    if shape is not None:
        if len(shape) != t.dim():
            raise ValueError(f"{name} must have {len(shape)} dimensions, got shape {tuple(t.shape)}")
        for i, s in enumerate(shape):
            if s is not None and t.shape[i] != s:
                want = tuple("*" if x is None else x for x in shape)
                raise ValueError(f"{name} must have shape {want}, got {tuple(t.shape)} (dimension {i} differs)")
    return t


def check_same_device(*named: tuple) -> None:
    """``check_same_device(("a", a), ("b", b), ...)``: all tensors on the device of the first."""
    first_name, first = named[0]
    for name, t in named[1:]:
        if not _same_device(t.device, first.device):
            raise ValueError(
                f"{first_name} is on {first.device} but {name} is on {t.device}; "
                f"{first_name} and {name} must be on one device"
            )


def check_int(name: str, value, minimum: Optional[int] = None, maximum: Optional[int] = None) -> int:
    """``value`` as an int within bounds: a Python or numpy integer (anything with
    ``__index__``), or a ``torch.SymInt`` while tracing; bools and tensors are refused.

    Under dynamo a SymInt looks like an ``int`` (``isinstance(v, torch.SymInt)`` is
    False there), so while compiling an ``int`` is passed through as it is: reading a
    data-dependent one (``operator.index``, a comparison) would need a guard."""
    if isinstance(value, torch.SymInt) or (
            torch.compiler.is_compiling() and isinstance(value, int) and not isinstance(value, bool)):
        return value
    if isinstance(value, (bool, torch.Tensor)) or not hasattr(type(value), "__index__"):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    value = operator.index(value)
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ValueError(f"{name} must be <= {maximum}, got {value}")
    return value


def as_offset(name: str, offset, like: torch.Tensor, dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """``offset`` as a tensor: tensors pass unchanged; a list / tuple / numpy array of ints
    becomes a tensor on ``like``'s device, of ``dtype`` when given (the dtype of an offset it
    must match), else int32/int64 numpy arrays keep theirs and the rest become int64."""
    if isinstance(offset, torch.Tensor):
        return offset
    if isinstance(offset, (list, tuple)) or type(offset).__module__ == "numpy":
        array = np.asarray(offset) if type(offset).__module__ == "numpy" else None
        if array is not None and array.dtype.kind in "iu" and array.dtype not in (np.int32, np.int64):
            # uint8, int16, ...: torch has no such index dtype; the values checks see them in int64
            if array.size and array.max(initial=0) > np.iinfo(np.int64).max:
                raise ValueError(f"{name} has values beyond int64: {array.max()}")
            offset = array.astype(np.int64)
        try:
            t = torch.as_tensor(offset)
        except (TypeError, ValueError, RuntimeError):
            t = None
        if t is not None and t.dim() == 1 and t.numel() == 0:
            t = t.long()  # [] has no dtype: no clouds
        if t is not None and t.dtype in INDEX_DTYPES and t.dim() == 1:
            if dtype is not None and dtype in INDEX_DTYPES and t.dtype != dtype:
                if t.numel() and int(t.max()) > torch.iinfo(dtype).max:
                    raise ValueError(f"{name}: {int(t.max())} does not fit the {dtype} of the offset it goes with")
                t = t.to(dtype)
            return t.to(like.device)
    raise TypeError(
        f"{name} must be a 1-D int32/int64 tensor (or a list / numpy array of ints) of the cumulative end row "
        f"of each cloud, got {type(offset).__name__}"
    )


def check_offset(
    name: str,
    offset,
    n: Optional[int] = None,
    device=None,
    batch: Optional[int] = None,
    check_values: Optional[bool] = None,
) -> torch.Tensor:
    """Check a packed-cloud ``offset``: ``(B,)`` int32/int64 cumulative end indices.

    * ``n``: the number of rows the offsets index (``offset[-1] == n``);
      ``None`` skips that test.
    * ``device``: required device (tensor, string or ``torch.device``).
    * ``batch``: required ``B`` (e.g. the length of a companion offset).
    * ``check_values``: see the module docstring (default: on the host only,
      i.e. for CPU tensors).

    Value checks: ``offset[0] >= 0``, non-decreasing, ``offset[-1] == n``.
    ``B = 0`` is legal only when ``n == 0``.
    """
    check_tensor(name, offset, ndim=1, dtypes=INDEX_DTYPES, device=device)
    b = offset.shape[0]
    if batch is not None and isinstance(b, int) and b != batch:
        raise ValueError(f"{name} has {b} clouds but must have {batch} (batch sizes of the offsets disagree)")
    if isinstance(b, int) and b == 0:
        if n is not None and isinstance(n, int) and n != 0:
            raise ValueError(f"{name} is empty (no clouds) but the data has {n} rows")
        return offset
    if values_checkable(offset, check_values):
        check_offset_values(name, offset.detach().tolist(), n)
    return offset


def check_offset_values(name: str, vals: list, n: Optional[int] = None) -> None:
    """Value checks of :func:`check_offset` on the non-empty list ``vals``."""
    if vals[0] < 0:
        raise ValueError(f"{name} must be non-negative; {name}[0] = {vals[0]}")
    for i in range(1, len(vals)):
        if vals[i] < vals[i - 1]:
            raise ValueError(
                f"{name} must be non-decreasing (cumulative end index per cloud); "
                f"{name}[{i}] = {vals[i]} < {name}[{i - 1}] = {vals[i - 1]}"
            )
    if n is not None and isinstance(n, int) and vals[-1] != n:
        raise ValueError(f"{name}[-1] must equal the number of rows ({n}), got {vals[-1]}")
