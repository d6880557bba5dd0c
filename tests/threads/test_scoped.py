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
