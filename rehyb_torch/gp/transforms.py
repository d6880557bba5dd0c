"""Input scaling as a module (the pattern of BoTorch's input transforms).

A model that sees its inputs in scaled units holds an :class:`AffineInput` as a submodule instead
of loose ``scale`` / ``offset`` buffers: the scaling is then part of the ``state_dict`` (keys
``<name>.scale``, ``<name>.offset``), follows ``.to()``, is validated on load, and every model
applies it the same way.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ._state import TransactionalLoad

__all__ = ["AffineInput"]


class AffineInput(TransactionalLoad, nn.Module):
    """``x~ = (x - offset) / scale`` elementwise over the last dimension: ``[..., d] -> [..., d]``.

    ``scale`` ``[d]`` (positive, finite; e.g. a priori length scales in physical units) and
    ``offset`` ``[d]`` (finite) are buffers.  With the default offset 0 the map is exactly
    ``x / scale`` (``x - 0 == x`` in IEEE arithmetic).

    Args:
        dim: input dimension ``d``.
        scale: ``[d]`` scales (default ones).
        offset: ``[d]`` offsets (default zeros).
        dtype: floating dtype of the buffers.
        name: prefix of the argument names in error messages (``"<name>_scale"``,
            ``"<name>_offset"``), as the models that build one from shorthand arguments call them.
    """

    def __init__(self, dim: int, scale: Any = None, offset: Any = None, dtype: torch.dtype = torch.float64,
                 name: str = "input") -> None:
        super().__init__()
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be a positive int, got {dim!r}")
        s = torch.ones(dim, dtype=dtype) if scale is None else torch.as_tensor(scale, dtype=dtype).clone()
        o = torch.zeros(dim, dtype=dtype) if offset is None else torch.as_tensor(offset, dtype=dtype).clone()
        sname, oname = f"{name}_scale", f"{name}_offset"
        if s.shape != (dim,) or not bool(torch.isfinite(s).all()) or not bool((s > 0).all()):
            raise ValueError(f"{sname} must be a finite positive tensor of shape [{dim}], got {tuple(s.shape)}: {s.tolist()}")
        if o.shape != (dim,) or not bool(torch.isfinite(o).all()):
            raise ValueError(f"{oname} must be a finite tensor of shape [{dim}], got {tuple(o.shape)}")
        self.dim = dim
        self.register_buffer("scale", s)
        self.register_buffer("offset", o)

    def forward(self, x: Tensor, dims: slice | None = None) -> Tensor:
        """Scaled ``x`` ``[..., d]``; with ``dims``, ``x`` ``[..., k]`` holds only those entries."""
        if dims is None:
            return (x - self.offset) / self.scale
        return (x - self.offset[dims]) / self.scale[dims]

    def inverse(self, z: Tensor) -> Tensor:
        """Physical ``x = z * scale + offset`` of scaled ``z`` ``[..., d]``."""
        return z * self.scale + self.offset

    def _validate_loaded(self) -> None:
        if not bool((self.scale > 0).all()):
            raise ValueError(f"loaded scale must be > 0, got {self.scale.tolist()}")
