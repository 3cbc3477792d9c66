"""Checks at the boundary where user data enters the library.

Every check raises a ``ValueError`` that names the argument, what was expected and what
came, before any state is changed (STYLE.md, item 9).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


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
