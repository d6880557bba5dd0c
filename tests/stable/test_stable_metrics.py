"""Delta_rep area (integral of |winding number|) against closed forms, a raster oracle and
similaritymeasures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rehyb_torch.stable.data import load_lasa_shape
from rehyb_torch.stable.metrics import area_between_curves, closed_polygon, winding_area


def _raster_abs_winding(P: np.ndarray, lo: float, hi: float, n: int) -> float:
    g = np.linspace(lo, hi, n)
    X, Y = np.meshgrid(g, g)
    pts = np.stack([X.ravel(), Y.ravel()], 1)
    A = P[None] - pts[:, None]
    B = np.roll(P, -1, 0)[None] - pts[:, None]
    ang = np.arctan2(A[..., 0] * B[..., 1] - A[..., 1] * B[..., 0], (A * B).sum(-1)).sum(1) / (2 * np.pi)
    return float(np.abs(np.round(ang)).sum() * (g[1] - g[0]) ** 2)


def test_closed_forms():
    sq = np.array([[0, 0], [2, 0], [2, 1], [0, 1.0]])
    assert winding_area(sq) == pytest.approx(2.0)
    assert winding_area(sq[::-1]) == pytest.approx(2.0)
    bowtie = np.array([[0, 0], [1, 1], [1, 0], [0, 1.0]])  # shoelace gives 0; two triangles of 1/4
    assert winding_area(bowtie) == pytest.approx(0.5)
    assert winding_area(np.concatenate([sq, sq])) == pytest.approx(4.0)  # doubly wound
    # two horizontal lines 3 apart over length 5: rectangle
    a = np.stack([np.linspace(0, 5, 11), np.zeros(11)], 1)
    b = np.stack([np.linspace(0, 5, 7), 3 * np.ones(7)], 1)
    assert area_between_curves(a, b) == pytest.approx(15.0)
    # crossing lines: y = x and y = 1 - x on [0, 1]: two triangles of 1/4
    c = np.stack([np.linspace(0, 1, 5), np.linspace(0, 1, 5)], 1)
    d = np.stack([np.linspace(0, 1, 9), 1 - np.linspace(0, 1, 9)], 1)
    assert area_between_curves(c, d) == pytest.approx(0.5)
    assert area_between_curves(c, c) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_self_intersecting_polygon_vs_raster(seed):
    P = np.random.default_rng(seed).normal(size=(10, 2))
    ref = _raster_abs_winding(P, -4, 4, 500)
    assert winding_area(P) == pytest.approx(ref, rel=0.03)


def test_against_similaritymeasures_on_lasa():
    import similaritymeasures as sm  # dev dependency (not imported by the library), see docs/stable.md
    s = load_lasa_shape("Sshape")
    a, b = s.demos[0].numpy(), s.demos[1].numpy()
    ours = area_between_curves(a, b)
    theirs = sm.area_between_two_curves(a, b)
    assert ours == pytest.approx(theirs, rel=0.01)
    assert ours == pytest.approx(214.3, abs=1.0)
    c = s.demos[3].numpy()
    assert area_between_curves(a, c) == pytest.approx(sm.area_between_two_curves(a, c), rel=0.03)


def test_area_validation():
    with pytest.raises(ValueError, match="curve_b"):
        area_between_curves(np.zeros((3, 2)), np.full((3, 2), np.nan))
    with pytest.raises(ValueError, match="curve_a"):
        closed_polygon(np.zeros((3, 3)), np.zeros((3, 2)))
    assert area_between_curves(torch.zeros(4, 2), torch.ones(1, 2)) == 0.0
