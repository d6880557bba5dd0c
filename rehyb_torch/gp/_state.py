"""Transactional, validated ``load_state_dict`` shared by every model of the package.

``nn.Module.load_state_dict`` copies tensor by tensor and reports key or shape errors only after
copying the others, so a failed load leaves a half-loaded model, and it accepts NaN, inf or
flipped bytes silently. :class:`TransactionalLoad` makes a load all-or-nothing:

1. **validate** the checkpoint against the module tree before anything is touched: every
   parameter and persistent buffer present (strict loads), a tensor of the same kind (floating,
   integer, bool), the current shape (or, for a buffer declared in ``_resizable_buffers``, the same
   number of dimensions with only the declared dimensions free), finite (unless the buffer is
   named in ``_nonfinite_ok``), and the CRC-32 of every tensor equal to the one stored in a
   ``state_crc`` entry (written by modules with ``_state_checksum = True``);
2. **snapshot** every parameter, buffer, attribute and generator state of the module tree, load
   (declared resizable buffers are re-allocated at the stored shape, in the module's dtype and
   device), and run each module's own consistency check ``_validate_loaded``;
3. on any failure, **restore** the snapshot bit for bit (the original tensor objects, so
   optimisers and views keep pointing at the live state) and re-raise.

Modules that validate their checkpoint completely themselves (``_state_validated_by_module =
True``, e.g. the LoG-GP) are skipped by step 1 and still covered by steps 2-3.

A checkpoint edited by hand on purpose loads once its ``state_crc`` entries are removed (they are
optional); every other check still applies.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

__all__ = ["TransactionalLoad", "CRC_KEY", "tensor_crc", "validate_state_dict"]

CRC_KEY = "state_crc"

_Snapshot = list[tuple[nn.Module, dict[str, Any], list[tuple[str, str, Tensor, Tensor]], list[tuple[Any, Any]]]]


def tensor_crc(t: Tensor) -> int:
    """CRC-32 of the bytes of ``t`` (contiguous, on the CPU), as a non-negative int64-safe int."""
    arr = t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
    return zlib.crc32(arr) & 0x7FFFFFFF


def _kind(t: Tensor) -> str:
    if t.dtype == torch.bool:
        return "bool"
    if t.is_complex():
        return "complex"
    return "floating" if t.is_floating_point() else "integer"


def _own_entries(mod: nn.Module) -> dict[str, Tensor]:
    out = {k: p for k, p in mod._parameters.items() if p is not None}
    skip = getattr(mod, "_non_persistent_buffers_set", set())
    out.update({k: b for k, b in mod._buffers.items() if b is not None and k not in skip})
    return out


def _covered_keys(state_dict: Mapping[str, Any], prefix: str) -> list[str]:
    """Keys a ``state_crc`` entry at ``prefix`` covers: every tensor below ``prefix`` (sorted),
    other ``state_crc`` entries excluded."""
    return sorted(
        k for k, v in state_dict.items()
        if k.startswith(prefix) and isinstance(v, Tensor) and k.rsplit(".", 1)[-1] != CRC_KEY
    )


def _crc_entry(state_dict: Mapping[str, Any], prefix: str) -> Tensor:
    keys = _covered_keys(state_dict, prefix)
    return torch.tensor([tensor_crc(state_dict[k]) for k in keys], dtype=torch.int64)


def _model_keys(root: nn.Module, prefix: str) -> set[str]:
    """State-dict keys of the parameters and persistent buffers the model holds below ``prefix``."""
    out = set()
    for name, mod in root.named_modules(remove_duplicate=False):
        p = f"{name}." if name else ""
        if p.startswith(prefix):
            out.update(p + k for k in _own_entries(mod))
    return out


def validate_state_dict(root: nn.Module, state_dict: Any, strict: bool = True) -> None:
    """Check ``state_dict`` against the module tree of ``root`` (step 1 of the module docstring).

    Raises ``ValueError`` naming the offending key and what was expected; touches nothing.
    """
    if not isinstance(state_dict, Mapping):
        raise ValueError(f"state_dict must be a mapping of names to tensors, got {type(state_dict).__name__}")
    missing: list[str] = []
    for name, mod in root.named_modules(remove_duplicate=False):
        if getattr(mod, "_state_validated_by_module", False):
            continue
        prefix = f"{name}." if name else ""
        free: dict[str, tuple[int, ...]] = dict(getattr(mod, "_resizable_buffers", {}))
        nonfinite_ok = set(getattr(mod, "_nonfinite_ok", ()))
        optional = set(getattr(mod, "_optional_state", ()))  # entries older checkpoints may lack
        for k, cur in _own_entries(mod).items():
            key = prefix + k
            if key not in state_dict:
                if strict and k not in optional:
                    missing.append(key)
                continue
            v = state_dict[key]
            if not isinstance(v, Tensor):
                raise ValueError(f"state_dict[{key!r}] must be a tensor, got {type(v).__name__}")
            if _kind(v) != _kind(cur):
                raise ValueError(f"state_dict[{key!r}] must be a {_kind(cur)} tensor like the model's, got {v.dtype}")
            if k in free:
                ok = v.dim() == cur.dim() and all(
                    a == b for i, (a, b) in enumerate(zip(v.shape, cur.shape)) if i not in free[k]
                )
                want = "[" + ", ".join("*" if i in free[k] else str(s) for i, s in enumerate(cur.shape)) + "]"
            else:
                ok = v.shape == cur.shape
                want = str(list(cur.shape))
            if not ok:
                raise ValueError(f"state_dict[{key!r}] has shape {list(v.shape)}, expected {want}")
            if v.is_floating_point() and k not in nonfinite_ok and not bool(torch.isfinite(v).all()):
                raise ValueError(f"state_dict[{key!r}] contains NaN or inf; a checkpoint must hold finite values")
    if missing:
        raise ValueError(f"state_dict is missing {missing[:8]}{' ...' if len(missing) > 8 else ''} (strict load)")
    _check_crcs(root, state_dict)


def _check_crcs(root: nn.Module, state_dict: Mapping[str, Any]) -> None:
    """Every ``state_crc`` entry of ``state_dict`` matches the tensors it covers (ValueError if not)."""
    for key, v in state_dict.items():
        if key.rsplit(".", 1)[-1] != CRC_KEY:
            continue
        prefix = key[: len(key) - len(CRC_KEY)]
        keys = _covered_keys(state_dict, prefix)
        if isinstance(v, Tensor) and v.dim() == 1 and v.shape[0] != len(keys):
            want = _model_keys(root, prefix)
            lost, extra = sorted(want - set(keys)), sorted(set(keys) - want)
            raise ValueError(
                f"corrupted checkpoint: state_dict[{key!r}] covers {v.shape[0]} tensors, {len(keys)} are present"
                + (f"; missing {lost[:8]}" if lost else "") + (f"; unexpected {extra[:8]}" if extra else "")
            )
        if not isinstance(v, Tensor) or v.dtype != torch.int64 or v.shape != (len(keys),):
            raise ValueError(f"corrupted checkpoint: state_dict[{key!r}] must be int64 of shape [{len(keys)}]")
        bad = [k for k, c in zip(keys, v.tolist()) if tensor_crc(state_dict[k]) != c]
        if bad:
            raise ValueError(f"corrupted checkpoint: CRC-32 mismatch in {bad[:8]} (state_dict[{key!r}])")


def _upgrade_legacy(root: nn.Module, state_dict: Any) -> Any:
    """A checkpoint of an earlier layout (see ``TransactionalLoad._upgrade_state``) in the current
    one.  Its ``state_crc`` entries are checked as written first, then recomputed for the new
    keys, so no corruption passes unnoticed."""
    if not isinstance(state_dict, Mapping):
        return state_dict
    out = dict(state_dict)
    changed = False
    for name, mod in root.named_modules(remove_duplicate=False):
        if isinstance(mod, TransactionalLoad):
            changed = mod._upgrade_state(out, f"{name}." if name else "") or changed
    if not changed:
        return state_dict
    _check_crcs(root, state_dict)
    for key in list(out):
        if key.rsplit(".", 1)[-1] == CRC_KEY:
            out[key] = _crc_entry(out, key[: len(key) - len(CRC_KEY)])
    return out


def _snapshot(root: nn.Module) -> _Snapshot:
    snap: _Snapshot = []
    for mod in root.modules():
        attrs = {k: v for k, v in mod.__dict__.items() if k not in ("_parameters", "_buffers", "_modules")}
        # generator states and one level of container contents (a loader that mutates a dict or
        # list attribute in place, or reseeds a generator, is reverted too)
        extra: list[tuple[Any, Any]] = []
        for v in attrs.values():
            if isinstance(v, torch.Generator):
                extra.append((v, v.get_state()))
            elif type(v) in (dict, list, set):
                extra.append((v, type(v)(v)))
        tensors = []
        for kind in ("_parameters", "_buffers"):
            for name, t in getattr(mod, kind).items():
                if t is not None:
                    tensors.append((kind, name, t, t.detach().clone()))
        snap.append((mod, attrs, tensors, extra))
    return snap


def _restore(snap: _Snapshot) -> None:
    with torch.no_grad():
        for mod, attrs, tensors, extra in snap:
            for k in [k for k in mod.__dict__ if k not in attrs and k not in ("_parameters", "_buffers", "_modules")]:
                del mod.__dict__[k]  # attributes a failed load added
            mod.__dict__.update(attrs)
            for kind, name, t, val in tensors:
                getattr(mod, kind)[name] = t
                if t.shape == val.shape and t.dtype == val.dtype:
                    t.copy_(val)
                else:  # pragma: no cover - resized in place by a custom loader
                    t.data = val
            for obj, st in extra:
                if isinstance(obj, torch.Generator):
                    obj.set_state(st)
                elif isinstance(obj, list):
                    obj[:] = st
                else:
                    obj.clear()
                    obj.update(st)


class TransactionalLoad:
    """Mixin for ``nn.Module`` subclasses: all-or-nothing, validated ``load_state_dict``.

    Class attributes a model may set:

    * ``_resizable_buffers``: ``{buffer name: dimensions whose size follows the data}``; such a
      buffer is re-allocated at the stored shape on load (e.g. ``{"X": (0,)}`` for ``[N, d]`` data).
    * ``_nonfinite_ok``: names of its own tensors that may hold NaN/inf sentinels.
    * ``_renamed_state``: ``{old: new}`` keys (relative to the module) of entries that moved in a
      later version; a checkpoint with the old keys is verified as written and loads renamed
      (``_upgrade_state`` may add more such rewrites).
    * ``_state_checksum``: write a ``state_crc`` entry (CRC-32 of every tensor of the subtree)
      into ``state_dict`` and reject a checkpoint whose bytes do not match it.

    and override ``_validate_loaded(self) -> None`` (raise ``ValueError`` if the loaded state is
    inconsistent, rebuild caches); it runs after the load, inside the transaction.
    """

    _resizable_buffers: ClassVar[dict[str, tuple[int, ...]]] = {}
    _nonfinite_ok: ClassVar[tuple[str, ...]] = ()
    _state_checksum: ClassVar[bool] = False
    _renamed_state: ClassVar[dict[str, str]] = {}

    def _validate_loaded(self) -> None:
        return None

    def _upgrade_state(self, state_dict: dict[str, Any], prefix: str) -> bool:
        """Rewrite, in place, entries of an earlier layout of this module (keys below ``prefix``)
        into the current one; True if anything changed.  The default applies ``_renamed_state``
        (an old key is renamed when the new one is absent); override to add more (call this)."""
        changed = False
        for old, new in self._renamed_state.items():
            if prefix + old in state_dict and prefix + new not in state_dict:
                state_dict[prefix + new] = state_dict.pop(prefix + old)
                changed = True
        return changed

    def state_dict(self, *args: Any, destination: Any = None, prefix: str = "", keep_vars: bool = False) -> Any:  # type: ignore[override]
        out = nn.Module.state_dict(self, *args, destination=destination, prefix=prefix, keep_vars=keep_vars)  # type: ignore[arg-type]
        if self._state_checksum:
            out[prefix + CRC_KEY] = _crc_entry(out, prefix)
        return out

    def _load_from_state_dict(self, state_dict: Any, prefix: str, local_metadata: Any, strict: bool,
                              missing_keys: list[str], unexpected_keys: list[str], error_msgs: list[str]) -> None:
        state_dict = {k: v for k, v in state_dict.items() if k != prefix + CRC_KEY}
        bufs: dict[str, Tensor] = self._buffers  # type: ignore[attr-defined]
        for name in self._resizable_buffers:
            v = state_dict.get(prefix + name)
            cur = bufs.get(name)
            if isinstance(v, Tensor) and cur is not None and v.shape != cur.shape:
                bufs[name] = torch.empty(v.shape, dtype=cur.dtype, device=cur.device)
        nn.Module._load_from_state_dict(self, state_dict, prefix, local_metadata, strict,  # type: ignore[arg-type]
                                        missing_keys, unexpected_keys, error_msgs)

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False):  # type: ignore[override]
        """``nn.Module.load_state_dict`` that validates first and leaves the module bit-identical
        on any failure.

        Raises ``ValueError`` for a non-mapping, a missing key (strict), a non-tensor, a wrong
        kind or shape, a NaN/inf tensor, a checksum mismatch or an inconsistent loaded state,
        ``RuntimeError`` for unexpected keys (strict, as ``nn.Module``); nothing is changed then.
        """
        state_dict = _upgrade_legacy(self, state_dict)  # type: ignore[arg-type]
        validate_state_dict(self, state_dict, strict)  # type: ignore[arg-type]
        snap = _snapshot(self)  # type: ignore[arg-type]
        try:
            result = nn.Module.load_state_dict(self, state_dict, strict=strict, assign=assign)  # type: ignore[arg-type]
            for mod in self.modules():  # type: ignore[attr-defined]
                if isinstance(mod, TransactionalLoad):
                    mod._validate_loaded()
            return result
        except BaseException:
            _restore(snap)
            raise
