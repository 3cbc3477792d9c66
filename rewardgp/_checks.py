"""Checks at the boundary where user data enters the library.

Every check raises a ``ValueError`` that names the argument, what was expected and what
came, before any state is changed (STYLE.md, item 9).
"""

from __future__ import annotations

import math
import numbers
import operator
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

#: Rounding slack of a sum of probabilities, in machine epsilons of its dtype per square root
#: of the number of terms (see :func:`sum_tolerance`).
SUM_ULPS = 16


def as_tensor(
    name: str,
    value: object,
    *,
    ndim: int | Sequence[int] | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | None = None,
) -> Tensor:
    """Return ``value`` as a tensor, checking its rank, dtype and device.

    Args:
        name: The argument's name, used in the error message.
        value: A tensor (lists and arrays are converted, taking ``dtype`` when given).
        ndim: The allowed number of dimensions.
        dtype: When given, a tensor must already have this dtype (no silent casts):
            a mix of dtypes is an error, not a conversion.
        device: When given, the tensor must live on this device.
    """
    if not isinstance(value, Tensor):
        try:
            value = torch.as_tensor(value, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name} must be a tensor of numbers; got {type(value).__name__}") from err
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if value.dim() not in allowed:
            want = " or ".join(str(a) for a in allowed)
            raise ValueError(f"{name} must have {want} dimensions; got shape {tuple(value.shape)}")
    if dtype is not None and value.dtype != dtype:
        raise ValueError(f"{name} must have dtype {dtype}; got {value.dtype}")
    if device is not None and value.device != torch.device(device):
        raise ValueError(f"{name} must be on device {device}; got {value.device}")
    if not (value.is_floating_point() or value.is_complex()) and dtype is None:
        value = value.to(torch.get_default_dtype())
    return value


def check_finite(name: str, value: Tensor) -> None:
    """Raise if ``value`` holds a nan or an infinity, naming the first offending index."""
    bad = ~torch.isfinite(value)
    if bad.any():
        index = tuple(int(i) for i in bad.nonzero()[0])
        where = index[0] if len(index) == 1 else index
        raise ValueError(f"{name} must be finite; got {value[index].item()} at index {where}")


def check_nonempty(name: str, value: Tensor) -> None:
    """Raise if ``value`` has no rows."""
    if value.shape[0] == 0:
        raise ValueError(f"{name} must not be empty; got shape {tuple(value.shape)}")


def check_same_length(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    """Raise if ``a`` and ``b`` differ in their first dimension."""
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{name_a} and {name_b} must have the same length; got {a.shape[0]} and {b.shape[0]}")


def check_like(name: str, value: Tensor, reference: Tensor, reference_name: str) -> None:
    """Raise if ``value`` has another dtype or device than ``reference``."""
    if value.dtype != reference.dtype:
        raise ValueError(f"{name} must have the dtype of {reference_name} ({reference.dtype}); got {value.dtype}")
    if value.device != reference.device:
        raise ValueError(f"{name} must be on the device of {reference_name} ({reference.device}); got {value.device}")


def as_int(name: str, value: object, *, minimum: int | None = None) -> int:
    """Return ``value`` as a Python ``int``, refusing what only looks like one.

    Python and numpy integers (and one-element integer tensors) are accepted; ``bool`` is
    refused (``horizon=True`` is a mistake, not a 1), and so are floats, even whole ones.

    Args:
        name: The argument's name, used in the error message.
        value: The integer.
        minimum: When given, the smallest allowed value.
    """
    want = (
        "an integer"
        if minimum is None
        else {0: "a non-negative integer", 1: "a positive integer"}.get(minimum, f"an integer >= {minimum}")
    )
    if isinstance(value, bool | np.bool_) or (isinstance(value, Tensor) and value.dtype == torch.bool):
        raise ValueError(f"{name} must be {want}; got {value!r} (bool)")
    try:
        out = int(operator.index(value))
    except TypeError:
        raise ValueError(f"{name} must be {want}; got {value!r} ({type(value).__name__})") from None
    if minimum is not None and out < minimum:
        raise ValueError(f"{name} must be {want}; got {out}")
    return out


def as_real(
    name: str,
    value: object,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    exclusive_minimum: bool = False,
) -> float:
    """Return ``value`` as a finite Python ``float`` within the given bounds.

    Python and numpy reals (and one-element real tensors) are accepted; ``bool``, strings,
    complex numbers and non-finite values are refused.

    Args:
        name: The argument's name, used in the error message.
        value: The number.
        minimum: When given, the lower bound.
        maximum: When given, the upper bound (inclusive).
        exclusive_minimum: Whether ``minimum`` itself is refused.
    """
    is_tensor = (
        isinstance(value, Tensor) and value.numel() == 1 and not (value.dtype == torch.bool or value.is_complex())
    )
    if isinstance(value, bool | np.bool_) or not (isinstance(value, numbers.Real) or is_tensor):
        raise ValueError(f"{name} must be a real number; got {value!r} ({type(value).__name__})")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite; got {out}")
    low = minimum is not None and (out <= minimum if exclusive_minimum else out < minimum)
    if low or (maximum is not None and out > maximum):
        if minimum is not None and maximum is not None:
            bounds = f"lie in {'(' if exclusive_minimum else '['}{minimum:g}, {maximum:g}]"
        elif minimum is not None:
            bounds = f"be {'>' if exclusive_minimum else '>='} {minimum:g}"
        else:
            bounds = f"be <= {maximum:g}"
        raise ValueError(f"{name} must {bounds}; got {out:g}")
    return out


def as_index_tensor(name: str, value: object, *, ndim: int | None = None) -> Tensor:
    """Return integer indices (a tensor, numpy array or nested list) as an ``int64`` tensor.

    A tensor keeps its device; arrays and lists land on the CPU. Floating, complex and
    boolean values are refused with their dtype: an index is never rounded.

    Args:
        name: The argument's name, used in the error message.
        value: The indices.
        ndim: When given, the required number of dimensions.
    """
    want = f"{name} must hold integers (an integer tensor, array or list)"
    if isinstance(value, Tensor):
        tensor = value
    else:
        try:
            tensor = torch.as_tensor(np.ascontiguousarray(value) if isinstance(value, np.ndarray) else value)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{want}; got {type(value).__name__}") from None
    if tensor.dtype == torch.bool or tensor.is_floating_point() or tensor.is_complex():
        raise ValueError(f"{want}; got {str(tensor.dtype).removeprefix('torch.')}")
    if ndim is not None and tensor.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions; got shape {tuple(tensor.shape)}")
    return tensor.long()


def sum_tolerance(dtype: torch.dtype, terms: int) -> float:
    """How far from 1 a sum of ``terms`` probabilities rounded to ``dtype`` may fall.

    ``SUM_ULPS * sqrt(terms) * eps(dtype)``. Each stored term is off by half an ulp and the
    summation's rounding grows like ``sqrt(terms)`` (like ``log(terms)`` for the pairwise sums
    of torch and numpy); 16 ulps leave a wide margin over both, and over the worst case
    (``terms`` ulps) up to 256 terms. A row wrong by its data rather than by rounding is far
    outside: for 5 terms the slack is 4.3e-6 in float32 and 7.9e-15 in float64.
    """
    return SUM_ULPS * math.sqrt(max(int(terms), 1)) * torch.finfo(dtype).eps


def coarser(*dtypes: torch.dtype) -> torch.dtype:
    """The floating dtype with the largest machine epsilon: the precision a mix was rounded to."""
    return max(dtypes, key=lambda dtype: torch.finfo(dtype).eps)
