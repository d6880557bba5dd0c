"""The contract every model of the package keeps, as a mixin of tests.

A test class inherits :class:`ModelContract` and declares small factories:

* ``make_model(dtype, seed)``: a model that has learned something (``seed`` changes the data, so
  two seeds give two different models);
* ``make_fresh(dtype)``: an untrained model of the same configuration to load into (default:
  ``make_model(dtype, seed=99)``);
* ``make_inputs(model)``: arguments of ``predict``;
* ``predict(model, inputs)``: a tuple of tensors (default ``model.predict(*inputs)``); must not
  change the model;
* ``bad_calls(model)``: ``(regex, fn)`` pairs; ``fn(model)`` must raise ``ValueError`` whose message
  matches ``regex`` (it names the argument) and leave the model unchanged;
* ``update(model)``: a valid learning step (used to check that copies are independent);
* ``inconsistent(sd)``: checkpoints that only the model's own post-load check rejects (they
  exercise the rollback rather than the pre-check).

and inherits the tests: ``state_dict`` round trip through ``torch.save`` /
``torch.load(weights_only=True)``; rejected corrupted checkpoints (NaN, inf, wrong shape, missing
key, not a tensor, flipped bytes where checksummed; inconsistent ones that are rolled back after
loading) with every tensor bit-identical afterwards;
rejected bad input with the model unchanged; float32 and float64; ``.to(dtype)`` moving every
floating tensor; ``copy.deepcopy`` and ``pickle`` round trips predicting identically.
"""

from __future__ import annotations

import copy
import io
import math
import pickle
from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import Tensor, nn

F32, F64 = torch.float32, torch.float64
CRC = "state_crc"


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Every leaf (tensor or plain value) of a nested dict/list/tuple, by path."""
    out: dict[str, Any] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}[{i}]"))
    else:
        out[prefix] = obj
    return out


def frozen(model: nn.Module) -> dict[str, Any]:
    """Copies of every parameter and buffer (persistent or not) and every state_dict leaf."""
    snap: dict[str, Any] = {}
    # state_dict first: a model may sync lazily kept buffers (generator state, checksums) into it
    for k, v in flatten(dict(model.state_dict())).items():
        snap["sd:" + k] = v.detach().clone() if isinstance(v, Tensor) else copy.deepcopy(v)
    for name, t in [*model.named_parameters(remove_duplicate=False), *model.named_buffers(remove_duplicate=False)]:
        snap["tensor:" + name] = t.detach().clone()
    return snap


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, Tensor) or isinstance(b, Tensor):
        if not (isinstance(a, Tensor) and isinstance(b, Tensor)) or a.shape != b.shape or a.dtype != b.dtype:
            return False
        return bool(torch.equal(a, b)) or bool(torch.equal(a.isnan(), b.isnan()) and torch.equal(a.nan_to_num(), b.nan_to_num()))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def assert_unchanged(before: dict[str, Any], after: dict[str, Any], allowed: tuple[str, ...] = ()) -> None:
    """Bit-identical state apart from the keys ending in one of ``allowed`` (rejection counters)."""
    keep = lambda k: not any(k.endswith(a) for a in allowed) and not k.endswith(CRC)  # noqa: E731
    bk, ak = {k for k in before if keep(k)}, {k for k in after if keep(k)}
    assert bk == ak, f"state keys changed: {sorted(bk ^ ak)[:8]}"
    diff = [k for k in sorted(bk) if not _same(before[k], after[k])]
    assert not diff, f"state changed: {diff[:8]}"


def same_outputs(a: tuple[Tensor, ...], b: tuple[Tensor, ...]) -> bool:
    return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))


class ModelContract:
    """Mixin of contract tests; see the module docstring for what a test class declares."""

    dtypes: tuple[torch.dtype, ...] = (F32, F64)  # dtypes the model supports
    rtol32, atol32 = 1e-3, 1e-4  # float32 vs float64 predictions
    checksummed = True  # the state_dict carries a CRC-32 (flipped bytes are rejected)
    changes_on_reject: tuple[str, ...] = ()  # state keys a rejected call may change (rejection counters)
    to_dtype_exempt: tuple[str, ...] = ()  # floating tensors kept in float64 on purpose by .to()

    # ---------------------------------------------------------------- factories (override)
    def make_model(self, dtype: torch.dtype, seed: int = 0) -> nn.Module:  # pragma: no cover - abstract
        raise NotImplementedError

    def make_fresh(self, dtype: torch.dtype) -> nn.Module:
        return self.make_model(dtype, seed=99)

    def make_inputs(self, model: nn.Module) -> tuple[Any, ...]:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(self, model: nn.Module, inputs: tuple[Any, ...]) -> tuple[Tensor, ...]:
        out = model.predict(*inputs)  # type: ignore[operator]
        return tuple(out) if isinstance(out, (tuple, list)) else (out,)

    def bad_calls(self, model: nn.Module) -> list[tuple[str, Callable[[nn.Module], Any]]]:  # pragma: no cover
        raise NotImplementedError

    def update(self, model: nn.Module) -> None:  # pragma: no cover - optional
        raise NotImplementedError

    def corruptions(self, sd: dict[str, Any]) -> dict[str, tuple[dict[str, Any], str]]:
        """``{case: (bad state_dict, regex the error message must match)}``; the tensor corrupted
        is the last floating one of the checkpoint (a copying loader would have taken the others)."""
        keys = [k for k, v in sd.items() if isinstance(v, Tensor) and v.is_floating_point() and v.numel() > 0
                and not any(k.endswith(a) for a in getattr(self, "nonfinite_keys", ()))]
        assert keys, "the checkpoint holds no floating tensor to corrupt"
        k = keys[-1]
        big = max(keys, key=lambda n: sd[n].numel())
        esc = k.replace(".", r"\.")
        cases: dict[str, tuple[dict[str, Any], str]] = {}
        bad = dict(sd)
        bad[k] = sd[k].clone().reshape(-1)
        bad[k][-1] = float("nan")
        cases["nan"] = ({**bad, k: bad[k].reshape(sd[k].shape)}, esc)
        bad = dict(sd)
        bad[k] = torch.full_like(sd[k], float("inf"))
        cases["all_inf"] = (bad, esc)
        cases["shape"] = ({**sd, k: torch.zeros(*sd[k].shape, 2, dtype=sd[k].dtype)}, esc)
        cases["missing"] = ({n: v for n, v in sd.items() if n != k}, esc)
        cases["not_tensor"] = ({**sd, k: sd[k].tolist()}, esc)
        if self.checksummed:
            v = sd[big].clone().contiguous()  # (a factor may be stored column-major)
            u8 = v.reshape(-1).view(torch.uint8)
            stride = v.element_size()
            u8[::stride] ^= 0x5A  # the lowest mantissa byte of every element: finite, slightly changed
            cases["flipped_bytes"] = ({**sd, big: v}, r"CRC|checksum|digest")
        return cases

    def inconsistent(self, sd: dict[str, Any]) -> dict[str, tuple[dict[str, Any], str]]:
        """Checkpoints that pass the per-tensor checks (right kinds and shapes, finite, no stale
        checksum) but fail the model's own consistency check *after* the tensors are loaded, so
        the rollback (not the pre-check) must restore the model; ``{}``: none for this model."""
        return {}

    # ---------------------------------------------------------------- helpers
    def _pair(self, dtype: torch.dtype = F64) -> tuple[nn.Module, tuple[Any, ...], tuple[Tensor, ...]]:
        m = self.make_model(dtype)
        inputs = self.make_inputs(m)
        return m, inputs, self.predict(m, inputs)

    @staticmethod
    def _roundtrip(sd: Any) -> Any:
        buf = io.BytesIO()
        torch.save(sd, buf)
        buf.seek(0)
        return torch.load(buf, weights_only=True)

    # ---------------------------------------------------------------- the contract
    def test_state_dict_round_trip_weights_only(self) -> None:
        m, inputs, out = self._pair()
        sd = self._roundtrip(m.state_dict())
        fresh = self.make_fresh(F64)
        try:
            before: tuple[Tensor, ...] | None = self.predict(fresh, inputs)
        except (ValueError, RuntimeError):  # an untrained model may refuse to predict
            before = None
        assert before is None or not same_outputs(before, out), "make_fresh must differ from make_model"
        fresh.load_state_dict(sd)
        assert same_outputs(self.predict(fresh, inputs), out)
        assert_unchanged(frozen(m), frozen(fresh))

    def test_corrupted_checkpoint_rejected_and_model_bit_identical(self) -> None:
        target, inputs, out = self._pair()
        other = self.make_model(F64, seed=1)
        good = self._roundtrip(other.state_dict())
        assert not same_outputs(self.predict(other, inputs), out), "seed must change the model"
        before = frozen(target)
        for case, (bad, match) in self.corruptions(good).items():
            with pytest.raises((ValueError, RuntimeError), match=match):
                target.load_state_dict(bad)
            assert_unchanged(before, frozen(target))
            assert same_outputs(self.predict(target, inputs), out), case
        # the transaction left a working model: the good checkpoint still loads
        target.load_state_dict(good)
        assert same_outputs(self.predict(target, inputs), self.predict(other, inputs))

    def test_inconsistent_checkpoint_is_rolled_back(self) -> None:
        target, inputs, out = self._pair()
        good = self._roundtrip(self.make_model(F64, seed=1).state_dict())
        cases = self.inconsistent({k: v for k, v in good.items() if not k.endswith(CRC)})
        if not cases:
            pytest.skip("every inconsistency of this model is caught before anything is loaded")
        twin = copy.deepcopy(target)
        before = frozen(target)
        for case, (bad, match) in cases.items():
            with pytest.raises(ValueError, match=match):
                target.load_state_dict(bad)
            assert_unchanged(before, frozen(target))
            assert same_outputs(self.predict(target, inputs), out), case
        # the derived, unsaved state (caches, generators, routing mirrors) was rolled back too:
        # the model goes on exactly like an untouched copy
        try:
            self.update(target)
            self.update(twin)
        except NotImplementedError:
            return
        assert same_outputs(self.predict(target, inputs), self.predict(twin, inputs))
        assert_unchanged(frozen(twin), frozen(target))

    def test_bad_input_raises_value_error_and_leaves_model_unchanged(self) -> None:
        m, inputs, out = self._pair()
        calls = self.bad_calls(m)
        assert calls
        before = frozen(m)
        for match, fn in calls:
            with pytest.raises(ValueError, match=match):
                fn(m)
            assert_unchanged(before, frozen(m), self.changes_on_reject)
        assert same_outputs(self.predict(m, inputs), out)

    def test_float32_and_float64(self) -> None:
        ref = self.make_model(F64)
        inputs = self.make_inputs(ref)
        want = self.predict(ref, inputs)
        for dtype in self.dtypes:
            m = self.make_model(dtype)
            got = self.predict(m, self.make_inputs(m))
            for g, w in zip(got, want):
                assert g.dtype == dtype, f"{dtype} model returned {g.dtype}"
                torch.testing.assert_close(g.double(), w, rtol=self.rtol32 if dtype == F32 else 1e-12,
                                           atol=self.atol32 if dtype == F32 else 1e-12)

    def test_to_dtype_moves_all_state(self) -> None:
        if F32 not in self.dtypes:
            pytest.skip("float64-only model")
        m, inputs, want = self._pair()
        m.to(F32)
        left = [n for n, t in [*m.named_parameters(), *m.named_buffers()]
                if t.is_floating_point() and t.dtype != F32 and not any(n.endswith(e) for e in self.to_dtype_exempt)]
        assert not left, f".to(float32) left {left[:8]} in float64"
        got = self.predict(m, self.make_inputs(m))
        for g, w in zip(got, want):
            assert g.dtype == F32
            torch.testing.assert_close(g.double(), w, rtol=self.rtol32, atol=self.atol32)
        m.to(F64)
        assert all(t.dtype == F64 for t in [*m.parameters(), *m.buffers()] if t.is_floating_point())
        fresh = self.make_fresh(F64)
        fresh.load_state_dict(self._roundtrip(m.state_dict()))
        assert same_outputs(self.predict(fresh, inputs), self.predict(m, inputs))

    def test_deepcopy_and_pickle(self) -> None:
        m, inputs, out = self._pair()
        before = frozen(m)
        for clone in (copy.deepcopy(m), pickle.loads(pickle.dumps(m))):
            assert same_outputs(self.predict(clone, inputs), out)
            assert_unchanged(before, frozen(clone))
            try:
                self.update(clone)
            except NotImplementedError:
                continue
            assert_unchanged(before, frozen(m))  # the copy is independent of the original
            with pytest.raises(AssertionError):
                assert_unchanged(before, frozen(clone))  # ... and did learn
