"""Movable-leaf parts of the LoG-GP (``rehyb_torch.loggp.leaf``, ``rehyb_torch.loggp.tree.TreeStructure``):
leaf GP maths (eqs. (6)-(7)), routing weights and aggregation (eqs. (8), (13)) against numpy oracles."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
import torch

from rehyb_torch.loggp.leaf import GPHyper, LeafGP, aggregate, aggregate_batch
from rehyb_torch.loggp.tree import TreeStructure

HYP = GPHyper((0.7, 1.3, 2.0), signal_std=1.2, noise_std=0.1)
HYP2 = GPHyper((0.3, 0.3), 1.0, 0.05)


def np_gp(X, Y, Xs, ls, sf, sn):
    """Closed-form GP posterior in numpy (independent oracle), eqs. (6)-(7)."""
    def k(A, B):
        d = (A[:, None, :] - B[None, :, :]) / ls
        return sf**2 * np.exp(-0.5 * (d**2).sum(-1))
    K = k(X, X) + sn**2 * np.eye(len(X))
    ks = k(X, Xs)
    mean = ks.T @ np.linalg.solve(K, Y)
    var = sf**2 - np.einsum("nm,nm->m", ks, np.linalg.solve(K, ks))
    return mean, var


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def grow(tree: TreeStructure, X, Y, hyp: GPHyper, n_bar: int, gen: torch.Generator,
         leaves: dict[int, LeafGP] | None = None) -> dict[int, LeafGP]:
    """The LoG-GP update loop on movable leaves: route (step 1), rank-one add, split when full."""
    leaves = {0: LeafGP.empty(n_bar, X.shape[1], Y.shape[1], X.dtype)} if leaves is None else leaves
    for i in range(X.shape[0]):
        lid = tree.route_sample(X[i].tolist(), gen)
        leaves[lid].add(X[i], Y[i], i, hyp)
        if leaves[lid].n >= n_bar:
            a, b, la, lb = tree.split(lid, leaves.pop(lid), hyp, gen)
            leaves[a], leaves[b] = la, lb
    return leaves


def test_leaf_rank_one_matches_numpy_and_refactor():
    g = torch.Generator().manual_seed(0)
    X = torch.rand(40, 3, generator=g, dtype=torch.float64) * 3
    Y = torch.stack([torch.sin(X[:, 0]) + X[:, 1], torch.cos(X[:, 2])], -1)
    leaf = LeafGP.empty(50, 3, 2)
    for i in range(40):
        if i % 2:
            leaf.predict_one(X[i], HYP)  # predict-then-update reuses v = L^{-1} k(X, x)
        if i % 4 == 3:
            leaf.predict_one(X[i - 1], HYP)  # a stale cache at another x must not be reused
        leaf.add(X[i], Y[i], i, HYP)
    Xs = torch.rand(7, 3, generator=g, dtype=torch.float64) * 3
    mean, var = leaf.predict(Xs, HYP)
    m_np, v_np = np_gp(X.numpy(), Y.numpy(), Xs.numpy(), np.array(HYP.lengthscale), 1.2, 0.1)
    np.testing.assert_allclose(mean.numpy(), m_np, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var.numpy(), v_np, rtol=1e-7, atol=1e-10)
    ref = leaf.clone()
    ref.refactor(HYP)
    np.testing.assert_allclose(ref.L.numpy(), leaf.L.numpy(), atol=1e-10)
    # alpha and the mean-Lipschitz bound ||alpha||_1 L_k
    K = np.exp(-0.5 * (((X.numpy()[:, None] - X.numpy()[None]) / np.array(HYP.lengthscale)) ** 2).sum(-1)) * 1.44
    alpha = np.linalg.solve(K + 0.01 * np.eye(40), Y.numpy())
    np.testing.assert_allclose(leaf.alpha().numpy(), alpha, rtol=1e-7, atol=1e-9)
    # finite-difference gradient of mu never exceeds the bound
    lip = leaf.mean_lipschitz(HYP)
    x0 = Xs[:1].clone().requires_grad_(True)
    grad = torch.autograd.functional.jacobian(lambda z: leaf.predict(z, HYP)[0][0], x0)
    assert float(grad[0].norm(dim=-1).max()) <= float(lip.max()) + 1e-9


def test_routing_weights_and_aggregation_match_numpy():
    g = torch.Generator().manual_seed(1)
    hyp = GPHyper((1.0, 1.0), 1.0, 0.05)
    tree = TreeStructure(overlap_ratio=0.3)
    X = torch.rand(200, 2, generator=g, dtype=torch.float64) * 4
    Y = torch.sin(X[:, :1]) * torch.cos(X[:, 1:])
    leaves = grow(tree, X, Y, hyp, 20, torch.Generator().manual_seed(3))
    assert sum(l.n for l in leaves.values()) == 200 and len(leaves) >= 8
    ids = sorted(int(i) for l in leaves.values() for i in l.ids[: l.n])
    assert ids == list(range(200))
    Xs = torch.rand(50, 2, generator=g, dtype=torch.float64) * 4
    leaf_ids, W = tree.weights_batch(Xs)
    np.testing.assert_allclose(W.sum(-1).numpy(), 1.0, atol=1e-12)
    n_overlap = 0
    for r in range(50):
        # weights: product of clamp(0.5 + (x_j - s)/o, 0, 1) along the path, computed here by hand
        w_hand = {}
        for lid in tree.leaf_ids():
            w, child = 1.0, lid
            while tree.parent[child] >= 0:
                par = tree.parent[child]
                pr = min(1.0, max(0.0, 0.5 + (float(Xs[r, tree.dim[par]]) - tree.val[par]) / tree.ovl[par]))
                w *= pr if tree.right[par] == child else 1.0 - pr
                child = par
            if w > 0:
                w_hand[lid] = w
        w_tree = tree.weights(Xs[r].tolist())
        assert w_tree.keys() == w_hand.keys()
        assert {leaf_ids[c]: float(W[r, c]) for c in range(len(leaf_ids)) if W[r, c] > 0} == w_tree  # batched == scalar
        assert tree.active_leaves_batch(Xs[r : r + 1]) == set(w_hand)
        gen = torch.Generator().manual_seed(9)
        state = gen.get_state()
        assert tree.route_sample(Xs[r].tolist(), gen) in w_hand
        assert torch.equal(gen.get_state(), state) == (len(w_hand) == 1)  # a draw only inside an overlap
        n_overlap += len(w_hand) > 1
        for k in w_hand:
            assert abs(w_tree[k] - w_hand[k]) < 1e-12
        # eq. (8) in numpy from per-leaf numpy GPs
        num, prec = 0.0, 0.0
        for lid, w in w_hand.items():
            L = leaves[lid]
            mu, var = np_gp(L.X[: L.n].numpy(), L.Y[: L.n].numpy(), Xs[r : r + 1].numpy(), np.ones(2), 1.0, 0.05)
            num += w / var[0] * mu[0, 0]
            prec += w / var[0]
        mean, s2, missing = aggregate(Xs[r], w_tree, leaves, hyp)
        assert not missing
        assert abs(float(mean[0]) - num / prec) < 1e-8 and abs(float(s2) - 1 / prec) < 1e-10
        mb, s2b, _, _ = aggregate_batch(Xs[r : r + 1], tree, leaves, hyp, 1)
        assert abs(float(mb[0, 0]) - num / prec) < 1e-8 and abs(float(s2b[0]) - 1 / prec) < 1e-10
    assert n_overlap > 0  # the overlap regions were exercised
    assert tree.active_leaves_batch(Xs) == {leaf_ids[c] for c in range(len(leaf_ids)) if bool((W[:, c] > 0).any())}
    # eq. (13): dropping a leaf changes exactly the predictions where it is active
    drop = leaf_ids[0]
    sub = {k: v for k, v in leaves.items() if k != drop}
    for r in range(50):
        w = tree.weights(Xs[r].tolist())
        m_full, _, _ = aggregate(Xs[r], w, leaves, hyp)
        m_sub, _, miss = aggregate(Xs[r], w, sub, hyp)
        assert (drop in w) == (miss == [drop])
        if drop not in w:
            assert torch.equal(m_full, m_sub)


def test_tree_copies_keep_routing_in_step_with_their_node_lists():
    """A deep copy / pickle of a tree grows like the original (routing reads the copied lists)."""
    g = torch.Generator().manual_seed(6)
    X = torch.rand(120, 2, generator=g, dtype=torch.float64)
    tree = TreeStructure(overlap_ratio=0.2)
    leaves = grow(tree, X[:60], X[:60, :1], HYP2, 10, torch.Generator().manual_seed(1))
    for other in (copy.deepcopy(tree), pickle.loads(pickle.dumps(tree))):
        a, b = copy.deepcopy(tree), other
        la = grow(a, X[60:], X[60:, :1], HYP2, 10, torch.Generator().manual_seed(2), {k: v.clone() for k, v in leaves.items()})
        lb = grow(b, X[60:], X[60:, :1], HYP2, 10, torch.Generator().manual_seed(2), {k: v.clone() for k, v in leaves.items()})
        assert a == b and a.num_nodes > tree.num_nodes and la.keys() == lb.keys()
        for x in X[::7]:
            assert a.weights(x.tolist()) == b.weights(x.tolist())
        assert tree.num_nodes < a.num_nodes  # the original is untouched


def test_split_keeps_every_sample_once():
    g = torch.Generator().manual_seed(2)
    tree = TreeStructure(overlap_ratio=0.05)
    leaf = LeafGP.empty(30, 3, 1)
    X = torch.rand(30, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 5.0, 2.0], dtype=torch.float64)
    for i in range(30):
        leaf.add(X[i], X[i, :1], 100 + i, HYP)
    lid, rid, lleaf, rleaf = tree.split(0, leaf, HYP, g)
    assert tree.dim[0] == 1  # widest dimension
    assert abs(tree.val[0] - float(X[:, 1].mean())) < 1e-12
    got = sorted(int(i) for l in (lleaf, rleaf) for i in l.ids[: l.n])
    assert got == list(range(100, 130)) and lleaf.n > 0 and rleaf.n > 0
    # the wire record: bit-identical rebuild (float32 cast on request); wrong shapes are refused
    rec = lleaf.to_dict(full=True)
    back = LeafGP.from_dict(rec, 30, HYP, 1)
    assert back.n == lleaf.n and torch.equal(back.L, lleaf.L) and torch.equal(back.z, lleaf.z)
    f32 = LeafGP.from_dict(lleaf.to_dict(), 30, HYP, 1, torch.float32)  # data only: refactorised
    assert f32.L.dtype == torch.float32 and torch.allclose(f32.L.double(), lleaf.L, atol=1e-5)
    with pytest.raises(ValueError, match=r"Y \[n, 2\]"):
        LeafGP.from_dict(rec, 30, HYP, 2)
    with pytest.raises(ValueError, match="inconsistent"):
        LeafGP.from_dict({**rec, "Y": rec["Y"] + 1.0}, 30, HYP, 1)
    # children are exact GPs of their data
    m, v = lleaf.predict(X[:3], HYP)
    m_np, v_np = np_gp(lleaf.X[: lleaf.n].numpy(), lleaf.Y[: lleaf.n].numpy(), X[:3].numpy(), np.array(HYP.lengthscale), 1.2, 0.1)
    np.testing.assert_allclose(m.numpy(), m_np, rtol=1e-8, atol=1e-10)


def test_single_leaf_matches_loggp_and_exact_gp():
    """Below N_bar samples both LoG-GPs are one exact GP: the movable leaf == LoGGP (gPoE) == ExactGP."""
    from rehyb_torch.gp import ExactGP, SEARDKernel
    from rehyb_torch.loggp import LoGGP

    g = torch.Generator().manual_seed(5)
    X = torch.rand(60, 3, generator=g, dtype=torch.float64) * 2
    Y = torch.stack([torch.sin(X[:, 0]) * X[:, 2], X[:, 1] ** 2], -1)
    tree, leaves = TreeStructure(), {0: LeafGP.empty(100, 3, 2)}
    peer = LoGGP(3, 2, n_bar=100, lengthscale=list(HYP.lengthscale), signal_std=1.2, noise_std=0.1,
                 hyper_update=None, aggregation="gpoe")
    for i in range(60):
        leaves[tree.route_sample(X[i].tolist(), g)].add(X[i], Y[i], i, HYP)
        peer.update(X[i], Y[i])
    exact = ExactGP(3, 2, kernel=SEARDKernel(3, lengthscale=torch.tensor(HYP.lengthscale), signal_std=1.2), noise_std=0.1)
    exact.set_data(X, Y)
    Xs = torch.rand(5, 3, generator=g, dtype=torch.float64) * 2
    me, ve = exact.predict(Xs)
    for r in range(5):
        m_o, v_o, _ = aggregate(Xs[r], tree.weights(Xs[r].tolist()), leaves, HYP)
        m_p, v_p = peer.predict(Xs[r])
        torch.testing.assert_close(m_o, m_p, rtol=1e-8, atol=1e-10)
        torch.testing.assert_close(m_o, me[r], rtol=1e-6, atol=1e-7)  # ExactGP factorises with bounded jitter
        assert abs(float(v_o) - float(ve[r, 0])) < 1e-7 and abs(float(v_o) - float(v_p[0])) < 1e-9
