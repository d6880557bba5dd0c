"""Tree construction, routing eq. (6), aggregation eqs. (9)/(8)/(13), error bound eqs. (10)-(12)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rehyb_torch.loggp import LoGGP

D, P = 3, 2


def _data(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, D, generator=g, dtype=torch.float64) * 2 - 1
    Y = torch.stack([torch.sin(3 * X[:, 0]) + X[:, 1], torch.cos(2 * X[:, 2])], 1)
    return X, Y + 0.05 * torch.randn(n, 2, generator=g, dtype=torch.float64)


def _model(**kw: object) -> LoGGP:
    base = dict(n_bar=30, lengthscale=0.5, signal_std=1.0, noise_std=0.1, overlap_ratio=0.2, seed=3)
    base.update(kw)
    return LoGGP(D, P, **base)  # type: ignore[arg-type]


def _tree(m: LoGGP) -> dict[str, np.ndarray]:
    nn_ = int(m.meta[0])
    return {k: getattr(m, k)[:nn_].numpy() for k in ("child", "split_dim", "split_val", "overlap", "node_slot")}


def _ref_prob(x: float, s: float, o: float) -> float:
    """Eq. (6) written out case by case."""
    if o == 0:
        return 1.0 if x > s else (0.0 if x < s else 0.5)
    if x < s - o / 2:
        return 0.0
    if x > s + o / 2:
        return 1.0
    return (x - s) / o + 0.5


def _ref_weights(m: LoGGP, x: np.ndarray) -> dict[int, float]:
    """Recursive product of eq. (6) probabilities along every path (independent of the model code)."""
    t = _tree(m)

    def rec(node: int, w: float) -> dict[int, float]:
        if t["child"][node, 0] < 0:
            return {node: w} if w > 0 else {}
        p = _ref_prob(float(x[t["split_dim"][node]]), float(t["split_val"][node]), float(t["overlap"][node]))
        out = rec(int(t["child"][node, 0]), w * (1 - p))
        out.update(rec(int(t["child"][node, 1]), w * p))
        return out

    return rec(0, 1.0)


def test_tree_invariants_and_split_rule() -> None:
    X, Y = _data(400)
    m = _model()
    m.update(X, Y)
    t = _tree(m)
    leaves = m.leaf_ids()
    assert len(leaves) == m.num_leaves and sum(int(m.count[t["node_slot"][l]]) for l in leaves) == 400
    assert all(int(m.count[t["node_slot"][l]]) <= 30 for l in leaves)
    inner = [n for n in range(len(t["child"])) if t["child"][n, 0] >= 0]
    assert len(inner) == len(leaves) - 1
    for n in inner:  # overlap is the configured ratio of a positive extent
        assert t["overlap"][n] > 0
    # storage invariant used by the potri symmetrisation: rows < count have a zero strict upper part
    mh = _model(hyper_update="rprop")
    mh.update(X, Y)
    for leaf in mh.leaf_ids():
        sl = int(mh.node_slot[leaf])
        c = int(mh.count[sl])
        assert torch.count_nonzero(torch.triu(mh.L[sl, :, :c, :], diagonal=1)) == 0
    # the root split: dimension of largest spread (in length-scale units, isotropic here) at the mean
    ext = X.max(0).values - X.min(0).values
    j = int(ext.argmax())
    m3 = _model(n_bar=400)
    m3.update(X, Y)
    m3._split(0)
    assert int(m3.split_dim[0]) == j
    assert abs(float(m3.split_val[0]) - float(X[:, j].mean())) < 1e-12
    assert abs(float(m3.overlap[0]) - 0.2 * float(ext[j])) < 1e-12
    # children were refactorised from scratch: they predict like exact GPs on their data
    for leaf in m3.leaf_ids():
        e = m3.export_leaf(leaf)
        n = e["X"].shape[0]
        for i in range(P):
            K = 1.0 * torch.exp(-0.5 * torch.cdist(e["X"], e["X"]) ** 2 / 0.25) + 0.01 * torch.eye(n, dtype=torch.float64)
            assert torch.allclose(e["L"][i], torch.linalg.cholesky(K), atol=1e-10)


def test_routing_probability_is_continuous_eq6() -> None:
    """Leaf weights equal the case-by-case eq. (6) product and vary continuously across the
    overlap edges (no jump at s +- o/2)."""
    X, Y = _data(300, seed=1)
    m = _model()
    m.update(X, Y)
    rng = np.random.default_rng(0)
    for x in rng.uniform(-1.2, 1.2, (200, D)):
        w = m.leaf_weights(torch.tensor(x))
        ref = _ref_weights(m, x)
        assert set(w) == set(ref)
        for k in w:
            assert abs(w[k] - ref[k]) < 1e-12
        assert abs(sum(w.values()) - 1.0) < 1e-12
    # continuity at the root's overlap edges
    j, s, o = int(m.split_dim[0]), float(m.split_val[0]), float(m.overlap[0])
    for edge in (s - o / 2, s + o / 2):
        for eps in (1e-6, 1e-9):
            lo, hi = np.zeros(D), np.zeros(D)
            lo[j], hi[j] = edge - eps, edge + eps
            wl, wh = m.leaf_weights(torch.tensor(lo)), m.leaf_weights(torch.tensor(hi))
            keys = set(wl) | set(wh)
            assert max(abs(wl.get(k, 0.0) - wh.get(k, 0.0)) for k in keys) < 10 * eps / o


def test_bernoulli_routing_frequency_matches_eq6() -> None:
    """Samples at a point inside the overlap go right with frequency p(x) (seeded generator)."""
    m = LoGGP(1, 1, n_bar=4, overlap_ratio=0.5, seed=11, noise_std=0.1)
    m.update(torch.tensor([[0.0], [1.0], [2.0], [3.0]]), torch.zeros(4, 1))
    m._split(0)
    s, o = float(m.split_val[0]), float(m.overlap[0])  # s = 1.5, o = 1.5
    x = s + 0.2 * o  # p = 0.7
    right = int(m.child[0, 1])
    hits = sum(m._route_from(0, np.array([x])) == right for _ in range(4000))
    assert abs(hits / 4000 - 0.7) < 0.03  # ~4.4 sigma


@pytest.mark.parametrize("aggregation", ["moe", "gpoe"])
def test_aggregation_matches_independent_oracle(aggregation: str) -> None:
    """MoE eq. (9) (mixture mean/variance) and gPoE paper 3 eq. (8) from per-leaf numpy GPs on the
    exported leaf data and independently computed weights; batched == single-point path."""
    X, Y = _data(300, seed=2)
    m = _model(aggregation=aggregation)
    m.update(X, Y)
    Xq = torch.tensor(np.random.default_rng(1).uniform(-1.1, 1.1, (60, D)))
    mean, var = m.predict(Xq)
    leaves = {l: m.export_leaf(l) for l in m.leaf_ids()}
    for r in range(60):
        x = Xq[r].numpy()
        w = _ref_weights(m, x)
        mus, vs, ws = [], [], []
        for l, wl in w.items():
            e = leaves[l]
            Xl, Yl = e["X"].numpy(), e["Y"].numpy()
            K = np.exp(-0.5 * ((Xl[:, None] - Xl[None]) ** 2).sum(-1) / 0.25) + 0.01 * np.eye(len(Xl))
            k = np.exp(-0.5 * ((Xl - x) ** 2).sum(-1) / 0.25)
            mus.append(k @ np.linalg.solve(K, Yl))
            vs.append(1.0 - k @ np.linalg.solve(K, k))
            ws.append(wl)
        mus_a, vs_a, ws_a = np.array(mus), np.array(vs)[:, None], np.array(ws)[:, None]
        if aggregation == "moe":
            mu_ref = (ws_a * mus_a).sum(0)
            var_ref = (ws_a * (vs_a + mus_a**2)).sum(0) - mu_ref**2
        else:
            prec = (ws_a / vs_a).sum(0)
            var_ref = np.broadcast_to(1.0 / prec, (P,))
            mu_ref = (ws_a / vs_a * mus_a).sum(0) / prec
        np.testing.assert_allclose(mean[r].numpy(), mu_ref, atol=1e-9)
        np.testing.assert_allclose(var[r].numpy(), var_ref, atol=1e-9)
        m1, v1 = m.predict(Xq[r])
        assert torch.allclose(m1, mean[r], atol=1e-12) and torch.allclose(v1, var[r], atol=1e-12)


def test_restricted_prediction_eq13_and_active_leaves() -> None:
    X, Y = _data(300, seed=3)
    m = _model(aggregation="gpoe")
    m.update(X, Y)
    Xq = torch.tensor(np.random.default_rng(2).uniform(-1, 1, (30, D)))
    A: set[int] = set()
    for x in Xq:
        A |= set(m.active_leaves(x))
    full = m.predict(Xq)
    sub = m.predict(Xq, leaves=A)  # all active leaves present: identical predictions (Theorem 1)
    assert torch.equal(full[0], sub[0]) and torch.equal(full[1], sub[1])
    # dropping a leaf active at x changes only the queries where it is active, as in eq. (13)
    x = Xq[0]
    act = m.active_leaves(x)
    if len(act) > 1:
        keep = set(act[1:])
        mu, var = m.predict(x, leaves=keep)
        w = m.leaf_weights(x)
        parts = [(w[l], *m._leaf_predict_one(int(m.node_slot[l]), x.numpy())) for l in keep]
        prec = sum(wl / v[0] for wl, _, v, _ in parts)
        assert abs(var[0].item() - 1 / prec) < 1e-10
    with pytest.raises(ValueError, match="leaves"):
        m.predict(Xq, leaves=[0])  # the root is not a leaf any more


def test_error_bound_formula_and_coverage() -> None:
    """eta(x) of eqs. (10)-(12) against a direct evaluation, and coverage on a GP sample."""
    g = torch.Generator().manual_seed(0)
    n_all = 500
    Xa = torch.rand(n_all, 1, generator=g, dtype=torch.float64) * 4
    ls, sf, sn = 0.5, 1.0, 0.05
    K = sf**2 * torch.exp(-0.5 * torch.cdist(Xa, Xa) ** 2 / ls**2) + 1e-8 * torch.eye(n_all, dtype=torch.float64)
    f = torch.linalg.cholesky(K) @ torch.randn(n_all, generator=g, dtype=torch.float64)
    tr, te = slice(0, 300), slice(300, n_all)
    y = f[tr] + sn * torch.randn(300, generator=g, dtype=torch.float64)
    for agg in ("moe", "gpoe"):
        m = LoGGP(1, 1, n_bar=60, lengthscale=ls, signal_std=sf, noise_std=sn, overlap_ratio=0.1, aggregation=agg)
        m.update(Xa[tr], y[:, None])
        lo, hi = torch.tensor([0.0]), torch.tensor([4.0])
        eta = m.error_bound(Xa[te], lo, hi, delta=0.01, tau=1e-4)[:, 0]
        mu = m.predict(Xa[te])[0][:, 0]
        assert (torch.abs(f[te] - mu) <= eta).all()
        # direct evaluation at one point
        beta = 2 * math.log(1 ** 0.5 * m.num_leaves * 4.0) - 2 * math.log(0.01 * 2 * 1e-4)
        assert abs(m.beta(lo, hi, 0.01, 1e-4) - beta) < 1e-9
        x = Xa[te][0]
        w = m.leaf_weights(x)
        terms = []
        for l, wl in w.items():
            s = int(m.node_slot[l])
            mu_l, v_l, _ = m._leaf_predict_one(s, x.numpy())
            e = m.export_leaf(l)
            alpha = torch.cholesky_solve(e["Y"], e["L"][0])
            n = e["X"].shape[0]
            Lk = sf**2 * math.exp(-0.5) / ls
            Lmu = Lk * alpha.abs().sum().item()  # Hoelder form of Lederer Thm 3.1 (<= sqrt(n) ||alpha||_2 L_k)
            om = math.sqrt(2 * 1e-4 * Lk * (1 + n * sf**2 / sn**2))
            terms.append((wl, v_l[0], Lmu, om))
        if agg == "gpoe":
            s2 = 1 / sum(wl / v for wl, v, _, _ in terms)
            c = [wl * s2 / v for wl, v, _, _ in terms]
        else:
            c = [wl / sum(t[0] for t in terms) for t in terms for wl in [t[0]]]
        # L_f: Lederer Thm 3.2 with delta / 2 (d = 1, r = 4), beta with the other delta / 2
        s_, r2 = sf / ls, 1 + math.sqrt(2)
        lip_ = sf**2 / ls**2 * (((r2**0.5 + r2**1.5) * math.exp(-0.5 * r2)) / ls + 2 * math.exp(-0.5) / ls)
        lf = math.sqrt(2 * math.log(2 / 0.005)) * s_ + 12 * math.sqrt(6) * max(s_, math.sqrt(4.0 * lip_))
        beta = beta - 2 * math.log(0.5)
        ref = sum(ci * (math.sqrt(beta) * math.sqrt(v) + Lmu * 1e-4 + math.sqrt(beta) * om) for ci, (_, v, Lmu, om) in zip(c, terms)) + lf * 1e-4
        assert abs(eta[0].item() - ref) < 1e-9 * max(1.0, ref)
    with pytest.raises(ValueError, match="upper"):
        m.error_bound(Xa[te], hi, lo)


def test_duplicates_constant_dims_far_points_and_max_leaves() -> None:
    m = _model(n_bar=20)
    x = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    for _ in range(200):  # identical inputs: zero spread in every dim
        m.update(x, torch.tensor([1.0, 2.0]))
    # a full leaf at one input keeps its n_bar most recent samples instead of splitting
    assert m.num_samples == 20 and m.num_leaves == 1 and m.num_discarded == 180
    mu, var = m.predict(x)
    assert torch.isfinite(mu).all() and torch.allclose(mu, torch.tensor([1.0, 2.0], dtype=torch.float64), atol=0.01)
    # constant dimension plus far-away points
    X, Y = _data(200, seed=4)
    X[:, 1] = 7.0
    m2 = _model(n_bar=20)
    m2.update(X, Y)
    m2.update(torch.tensor([1e6, -1e6, 1e6]), torch.tensor([0.5, 0.5]))
    far = torch.tensor([[1e8, 0.0, 0.0], [-1e8, 7.0, 3.0]], dtype=torch.float64)
    mu, var = m2.predict(far)
    assert torch.isfinite(mu).all() and torch.isfinite(var).all()
    assert all(int(m2.split_dim[n]) != 1 for n in range(int(m2.meta[0])) if int(m2.child[n, 0]) >= 0)
    # leaf cap: samples routed into a full leaf are discarded and counted
    m3 = _model(n_bar=10, max_leaves=4)
    m3.update(*_data(200, seed=5))
    assert m3.num_leaves == 4 and m3.num_samples + m3.num_discarded == 200 and m3.num_discarded > 0
    assert m3.capacity <= 4
