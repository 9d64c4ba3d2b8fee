"""Batch dataclasses of numpy arrays: collate per-environment items, replace some environments.

Objects and wall segments differ in number between environments, so those arrays are padded along
their `RAGGED_AXIS` (of the batched array) to the largest count; padding is 0 / False / -1 by dtype
unless `PAD` names another value, and -1 in an index field marks an empty slot. Padding never changes
what an environment renders or simulates, so an environment's results do not depend on its batch.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self

import numpy as np


def _pad_value(arr: np.ndarray, override: Any = None) -> Any:
    if override is not None:
        return override
    if arr.dtype == np.bool_:
        return False
    if np.issubdtype(arr.dtype, np.integer):
        return -1
    return 0


def _pad_to(arr: np.ndarray, axis: int, size: int, value: Any = None) -> np.ndarray:
    missing = size - arr.shape[axis]
    if missing <= 0:
        return arr
    widths = [(0, 0)] * arr.ndim
    widths[axis] = (0, missing)
    return np.pad(arr, widths, constant_values=_pad_value(arr, value))


class Batched:
    """Mixin for dataclasses whose ndarray fields all lead with the environment axis."""

    RAGGED_AXIS: ClassVar[int | None] = None  # axis of the batched arrays that is padded, if any
    PAD: ClassVar[dict[str, Any]] = {}  # padding values that differ from the dtype default

    def _arrays(self) -> dict[str, np.ndarray]:
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)  # type: ignore[arg-type]
            if isinstance(getattr(self, f.name), np.ndarray)
        }

    @classmethod
    def collate(cls, items: list[dict[str, Any]]) -> Self:
        """Stack per-environment dicts (arrays without the environment axis; other values shared)."""
        out: dict[str, Any] = {}
        for name, first in items[0].items():
            if not isinstance(first, np.ndarray):
                out[name] = first
                continue
            arrays = [np.asarray(item[name]) for item in items]
            if cls.RAGGED_AXIS is not None and first.ndim >= cls.RAGGED_AXIS:
                axis = cls.RAGGED_AXIS - 1
                size = max(a.shape[axis] for a in arrays)
                arrays = [_pad_to(a, axis, size, cls.PAD.get(name)) for a in arrays]
            out[name] = np.stack(arrays)
        return cls(**out)

    def assign(self, env: np.ndarray, other: Self) -> None:
        """Overwrite environments `env` with the environments of `other` (same order), padding as needed."""
        for name, arr in self._arrays().items():
            new = getattr(other, name)
            axis = self.RAGGED_AXIS
            if axis is not None and arr.ndim > axis:
                size = max(arr.shape[axis], new.shape[axis])
                pad = self.PAD.get(name)
                arr, new = _pad_to(arr, axis, size, pad), _pad_to(new, axis, size, pad)
                setattr(self, name, arr)
            arr[env] = new

    def select(self, env: np.ndarray) -> Self:
        """A new batch holding environments `env` (copies)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}  # type: ignore[arg-type]
        return type(self)(
            **{k: (v[env].copy() if isinstance(v, np.ndarray) else v) for k, v in values.items()}
        )
