"""rehyb_torch.threads.scoped: the decorator form of hot_path."""

from __future__ import annotations

import pytest
import torch

from rehyb_torch import threads as rt


def test_scoped_runs_inside_hot_path_and_restores() -> None:
    seen: list[int] = []

    @rt.scoped(0)  # tiny work: one thread
    def f(a: int, b: int = 1) -> int:
        seen.append(torch.get_num_threads())
        return a + b

    n = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        assert f(1, b=2) == 3 and seen[-1] == 1 and torch.get_num_threads() == 2 and rt.last_choice() == 1
        with rt.num_threads(2):  # an override is used as given
            f(0)
            assert seen[-1] == 2
        assert f.__name__ == "f" and rt.last_choice() == 2
    finally:
        torch.set_num_threads(n)


def test_scoped_flops_callable_and_restore_on_error() -> None:
    calls: list[tuple] = []

    def flops(x: int) -> float:
        calls.append((x,))
        return 0.0

    @rt.scoped(flops)
    def g(x: int) -> None:
        raise RuntimeError("boom")

    n = torch.get_num_threads()
    with pytest.raises(RuntimeError, match="boom"):
        g(7)
    assert calls == [(7,)] and torch.get_num_threads() == n


def test_thread_budget_lets_an_outer_hot_path_exceed_the_glue_pool(monkeypatch: pytest.MonkeyPatch) -> None:
    """experiment_threads(2): glue on one thread, a big outermost hot path on two, a nested one
    never above its parent, an override as given, small calls on one."""
    monkeypatch.setattr(rt, "free_cores", lambda max_age=0.0: 2)  # pretend an idle 2-core machine
    n0, b0 = torch.get_num_threads(), rt.get_thread_budget()
    blas0 = [get() for get, _ in rt.BlasThreadLimit._get_fns()]
    seen: list[tuple[str, int]] = []

    @rt.scoped(1e9)
    def big() -> None:
        seen.append(("big", torch.get_num_threads()))
        inner()

    @rt.scoped(1e9)
    def inner() -> None:
        seen.append(("inner", torch.get_num_threads()))

    @rt.scoped(0)
    def small() -> None:
        seen.append(("small", torch.get_num_threads()))

    try:
        rt.experiment_threads(2)
        assert torch.get_num_threads() == 1 and rt.get_thread_budget() == 2
        assert all(get() == 1 for get, _ in rt.BlasThreadLimit._get_fns())  # numpy/scipy glue on one thread
        big()
        small()
        assert seen == [("big", 2), ("inner", 2), ("small", 1)] and torch.get_num_threads() == 1
        rt.set_thread_budget(1)
        big()
        assert seen[-2:] == [("big", 1), ("inner", 1)]
        rt.set_thread_budget(None)  # no budget: capped by torch's pool (1 here)
        big()
        assert seen[-2][1] == 1
        with rt.num_threads(2):  # an override is used as given
            small()
        assert seen[-1] == ("small", 2)
        with pytest.raises(ValueError, match="n must be a positive int"):
            rt.experiment_threads(0)
        with pytest.raises(ValueError, match="n must be"):
            rt.set_thread_budget(-1)
    finally:
        rt.set_thread_budget(b0)
        torch.set_num_threads(n0)
        for (_get, set_), k in zip(rt.BlasThreadLimit._get_fns(), blas0):
            set_(k)
