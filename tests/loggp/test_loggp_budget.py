"""Work per update inside a control budget: incremental capacity growth (bounded copy per update,
same model as a preallocated one, mid-growth checkpoints, copies and pickles continue
identically), the sliced release of replaced buffers, the accept-if-improves RPROP rule, the
predict-then-update reuse of the kernel solve, and the batched random draws and LAPACK calls
behind them -- each against an independent oracle."""

from __future__ import annotations

import copy
import io
import math
import pickle

import numpy as np
import pytest
import torch

from rehyb_torch.loggp import HyperAdaptation, LoGGP, _blas
from rehyb_torch.loggp import model as loggp_model

F64 = torch.float64


def _stream(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=F64)
    Y = torch.cat([torch.sin(6 * X[:, :1]), torch.cos(4 * X[:, 1:])], 1) + 0.05 * torch.randn(n, 2, generator=g, dtype=F64)
    return X, Y


def _kw(spread: bool = False, accept: str = "always", **extra: object) -> dict[str, object]:
    ad = HyperAdaptation(outputs="cycle", prior_std=0.3, spread=spread, accept=accept)  # type: ignore[arg-type]
    return {"n_bar": 12, "overlap_ratio": 0.3, "lengthscale": 0.3, "noise_std": 0.1, "hyper_update": "rprop", "adaptation": ad, "aggregation": "gpoe", **extra}


def _np_lml(X: np.ndarray, y: np.ndarray, th: np.ndarray) -> float:
    """Eq. (3) by a dense numpy Cholesky."""
    ls, sf, sn = np.exp(th[:-2]), math.exp(th[-2]), math.exp(th[-1])
    D = (((X[:, None, :] - X[None, :, :]) / ls) ** 2).sum(-1)
    K = sf**2 * np.exp(-0.5 * D) + sn**2 * np.eye(len(X))
    Lc = np.linalg.cholesky(K)
    a = np.linalg.solve(Lc, y)
    return float(-0.5 * a @ a - np.log(np.diag(Lc)).sum() - 0.5 * len(X) * math.log(2 * math.pi))


def test_incremental_growth_equals_preallocated_model_and_bounds_copies(monkeypatch: pytest.MonkeyPatch) -> None:
    X, Y = _stream(3000)
    grow = LoGGP(2, 2, **_kw())  # type: ignore[arg-type]
    pre = LoGGP(2, 2, initial_slots=1000, **_kw())  # type: ignore[arg-type]

    def no_sync_growth(new_S: int) -> None:
        raise AssertionError("synchronous whole-buffer growth")

    def no_rushed_growth() -> None:
        raise AssertionError("growth completed at once: the free slots ran out first")

    monkeypatch.setattr(grow, "_grow", no_sync_growth)
    # every update here is heavy (a step on every sample): the copies that wait for light
    # updates must still finish every growth before its reserve of free slots is used up
    monkeypatch.setattr(grow, "_grow_finish", no_rushed_growth)
    caps, max_units, checked = {grow.capacity}, 0, 0
    for k in range(3000):
        before = int(grow.meta[6]) if int(grow.meta[5]) else 0
        grow.update(X[k], Y[k])
        pre.update(X[k], Y[k])
        caps.add(grow.capacity)
        if int(grow.meta[5]):
            units = int(grow.meta[6]) - before
            max_units = max(max_units, units)
            assert units <= grow._grow_rate()
            # invariant: every slot already copied equals the live slot, except those changed
            # by heavy updates (split, hyperparameter step) whose copies wait for a light one
            nxt = min(int(grow.meta[6]), grow.capacity)
            if nxt and k % 7 == 0:
                views = grow._mig["views"]
                waiting = set(grow._st["touched"])
                same = [j for j in range(nxt) if j not in waiting]
                for name in ("X", "Y", "L", "z", "count", "log_ls", "rp_step", "slot_node"):
                    assert np.array_equal(views[name][same], grow._a[name][same]), name
                checked += 1
    assert len(caps) >= 5 and checked > 0  # several growths happened, none synchronous
    assert 0 < max_units * grow._slot_bytes() <= 1 << 18  # at most 256 KiB of slot buffers copied per update
    used = int(grow.meta[1])
    assert used == int(pre.meta[1]) and grow.leaf_ids() == pre.leaf_ids()
    for name in ("X", "Y", "L", "z", "count", "log_ls", "log_sf", "log_sn", "rp_step", "rp_prev"):
        assert torch.equal(getattr(grow, name)[:used], getattr(pre, name)[:used]), name
    Xq = torch.rand(40, 2, generator=torch.Generator().manual_seed(3), dtype=F64)
    assert torch.equal(grow.predict(Xq)[0], pre.predict(Xq)[0])
    assert used <= grow.capacity <= 1.5 * used + 16  # memory stays proportional to the leaves


def test_growth_copies_stay_out_of_updates_that_step_or_split() -> None:
    """Capacity growth copies slots on light updates: an update that ran an O(N_bar^3) step (or a
    split) copies nothing unless the growth is behind; the model equals a preallocated one."""
    X, Y = _stream(3000, seed=2)
    ad = HyperAdaptation(outputs="cycle", prior_std=0.3, every=2)
    kw = {**_kw(), "adaptation": ad}
    grow = LoGGP(2, 2, **kw)  # type: ignore[arg-type]
    pre = LoGGP(2, 2, initial_slots=1000, **kw)  # type: ignore[arg-type]
    flags = {"step": False, "copy": False}
    step, units = grow._hyper_step, grow._grow_units

    def rec_step(*a: object) -> bool:
        flags["step"] = True
        return step(*a)  # type: ignore[arg-type]

    def rec_units(lo: int, hi: int) -> None:
        flags["copy"] = flags["copy"] or hi > lo
        units(lo, hi)

    grow._hyper_step, grow._grow_units = rec_step, rec_units  # type: ignore[method-assign]
    heavy_copy = light_copy = heavy = 0
    for k in range(3000):
        flags["step"] = flags["copy"] = False
        grow.update(X[k], Y[k])
        pre.update(X[k], Y[k])
        heavy += flags["step"]
        heavy_copy += flags["step"] and flags["copy"]
        light_copy += (not flags["step"]) and flags["copy"]
    assert heavy > 1000 and light_copy > 20
    assert heavy_copy <= 0.1 * light_copy
    used = int(grow.meta[1])
    for name in ("X", "Y", "L", "z", "count", "log_ls", "log_sf", "rp_step"):
        assert torch.equal(getattr(grow, name)[:used], getattr(pre, name)[:used]), name


def test_deferred_growth_work_stays_bounded_when_every_update_is_heavy() -> None:
    """With a step on every sample (every update heavy) the deferred copies and page releases
    still run at least every ``_DEFER_MAX + 1`` updates: the list of changed slots stays short
    and the replaced buffers are given back."""
    from rehyb_torch.loggp import store

    X, Y = _stream(6000, seed=3)
    m = LoGGP(2, 2, **_kw(n_bar=100))  # type: ignore[arg-type]
    longest, released_after, switched_at = 0, None, None
    for k in range(6000):
        had = bool(m._release)
        m.update(X[k], Y[k])
        longest = max(longest, len(m._st["touched"]), m._st["defer"])
        if not had and m._release and switched_at is None:
            switched_at = k  # a growth switched: its old buffers now wait to be released
        if switched_at is not None and released_after is None and not m._release:
            released_after = k - switched_at
    assert switched_at is not None and released_after is not None
    assert store._DEFER_MAX == 8 and longest <= 10
    # one 1 MiB slice per release step, at least one step every 9 updates
    assert released_after <= 9 * 64


def test_growth_completed_at_once_carries_the_slots_changed_while_copies_waited() -> None:
    """A growth finished at once (free slots ran out) first copies the slots that heavy updates
    changed since their copies: the model equals a preallocated one."""
    X, Y = _stream(3000, seed=4)
    grow = LoGGP(2, 2, **_kw())  # type: ignore[arg-type]
    pre = LoGGP(2, 2, initial_slots=1000, **_kw())  # type: ignore[arg-type]
    finished = 0
    for k in range(3000):
        grow.update(X[k], Y[k])
        pre.update(X[k], Y[k])
        if int(grow.meta[5]) and grow._st["touched"] and int(grow.meta[6]) > 0:
            grow._grow_finish()
            finished += 1
    assert finished >= 3
    used = int(grow.meta[1])
    for name in ("X", "Y", "L", "z", "count", "log_ls", "log_sf", "rp_step"):
        assert torch.equal(getattr(grow, name)[:used], getattr(pre, name)[:used]), name


def test_mid_growth_checkpoint_copy_and_pickle_continue_identically() -> None:
    X, Y = _stream(2500, seed=1)
    m = LoGGP(2, 2, **_kw())  # type: ignore[arg-type]
    k = 0
    while not (int(m.meta[5]) and int(m.meta[6]) > 3 and m.capacity >= 48):
        m.update(X[k], Y[k])
        k += 1
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    loaded = LoGGP(2, 2, **_kw())  # type: ignore[arg-type]
    loaded.load_state_dict(torch.load(buf, weights_only=True))
    others = [copy.deepcopy(m), pickle.loads(pickle.dumps(m)), loaded]
    for o in others:
        assert int(o.meta[5]) == int(m.meta[5]) and o._mig is not None
    for j in range(k, 2500):
        for mm in (m, *others):
            mm.update(X[j], Y[j])
    sa = m.state_dict()
    for o in others:
        sb = o.state_dict()
        assert sa.keys() == sb.keys()
        assert all(torch.equal(sa[key], sb[key]) for key in sa), [key for key in sa if not torch.equal(sa[key], sb[key])]


def test_inconsistent_growth_state_in_checkpoint_is_rejected() -> None:
    X, Y = _stream(200, seed=2)
    m = LoGGP(2, 2, **_kw())  # type: ignore[arg-type]
    m.update(X, Y)
    sd = m.state_dict()
    sd["meta"] = sd["meta"].clone()
    sd["meta"][5] = m.capacity - 1  # a growth "target" below the capacity
    sd["checksum"] = torch.zeros_like(sd["checksum"])
    del sd["checksum"]  # legacy path: no checksum, the counters are checked
    before = {k: v.clone() for k, v in m.state_dict().items()}
    with pytest.raises(ValueError, match="growth state"):
        m.load_state_dict(sd)
    after = m.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


@pytest.mark.skipif(loggp_model._MADVISE is None, reason="needs Linux madvise")
def test_replaced_buffer_pages_are_released_in_slices_outside_the_allocator_pages() -> None:
    t = torch.ones(3 << 20, dtype=F64)  # 24 MiB
    lo, hi = loggp_model._page_span(t)  # type: ignore[misc]
    p, nbytes = t.data_ptr(), t.numel() * 8
    assert lo % loggp_model._PAGE == 0 and hi % loggp_model._PAGE == 0 and p < lo < hi < p + nbytes
    m = LoGGP(2, 1)
    m._release.append([t, lo, hi])
    steps = 0
    while m._release:
        m._release_step()
        steps += 1
    assert steps == math.ceil((hi - lo) / (1 << 20)) + 1  # 1 MiB per update
    a = t.numpy()
    i0, i1 = (lo - p) // 8, (hi - p) // 8
    assert (a[:i0] == 1).all() and (a[i1:] == 1).all()  # first/last pages untouched
    assert (a[i0:i1] == 0).all()  # released pages read back as zeros
    assert loggp_model._page_span(torch.ones(100, dtype=F64)) is None  # small: freed at once


def test_accept_if_improves_keeps_only_steps_that_raise_the_log_posterior(monkeypatch: pytest.MonkeyPatch) -> None:
    X, Y = _stream(40, seed=4)
    m = LoGGP(2, 2, n_bar=100, lengthscale=[0.5, 0.4], signal_std=[0.8, 0.9], noise_std=0.2, hyper_update="rprop", adaptation=HyperAdaptation(prior_std=0.3, accept="improve", init_step=0.05))
    m.hyper_update = None
    m.update(X, Y)
    m.hyper_update = "rprop"
    a, tau = m._a, 0.3
    th0 = np.concatenate([m.init_log_ls.numpy(), m.init_log_sf.numpy()[:, None], m.init_log_sn.numpy()[:, None]], 1)

    def theta(i: int) -> np.ndarray:
        return np.concatenate([a["log_ls"][0, i], [a["log_sf"][0, i], a["log_sn"][0, i]]])

    def post(i: int) -> float:
        th = theta(i)
        return _np_lml(X.numpy(), Y[:, i].numpy(), th) - 0.5 * float(((th - th0[i]) ** 2).sum()) / tau**2

    # a step against the gradient lowers the objective: rejected, nothing but the step sizes change
    true_grad = m._lml_grad
    monkeypatch.setattr(m, "_lml_grad", lambda s, i, Kf=None, Xc=None: -10.0 * true_grad(s, i, Kf, Xc))
    before = {k: v.clone() for k, v in m.state_dict().items()}
    assert not m._hyper_step(0, [0])
    after = m.state_dict()
    for k, v in before.items():
        if k in ("rp_step", "rp_prev", "checksum"):
            continue
        assert torch.equal(v, after[k]), k
    assert torch.allclose(after["rp_step"][0, 0], 0.5 * before["rp_step"][0, 0]) and (after["rp_prev"][0, 0] == 0).all()
    assert torch.equal(after["rp_step"][0, 1], before["rp_step"][0, 1])
    # along the gradient (small steps): accepted, and the numpy log posterior rises every time
    monkeypatch.setattr(m, "_lml_grad", true_grad)
    a["rp_step"][0] = 0.01
    accepted = 0
    for r in range(12):
        i = r % 2
        p0 = post(i)
        ok = m._hyper_step(0, [i])
        accepted += ok
        assert post(i) > p0 if ok else post(i) == p0
    assert accepted >= 8
    # the kept factor is the Cholesky of the new kernel matrix
    for i in range(2):
        th = theta(i)
        ls, sf, sn = np.exp(th[:2]), math.exp(th[2]), math.exp(th[3])
        D = (((X.numpy()[:, None, :] - X.numpy()[None, :, :]) / ls) ** 2).sum(-1)
        Lc = np.linalg.cholesky(sf**2 * np.exp(-0.5 * D) + sn**2 * np.eye(40))
        assert np.abs(np.tril(m.L[0, i, :40, :40].numpy()) - Lc).max() < 1e-10


def test_predict_then_update_reuses_the_solve_and_gives_the_same_model(monkeypatch: pytest.MonkeyPatch) -> None:
    X, Y = _stream(1500, seed=5)
    a = LoGGP(2, 2, **_kw(max_active_leaves=4))  # type: ignore[arg-type]
    b = LoGGP(2, 2, **_kw(max_active_leaves=4))  # type: ignore[arg-type]
    calls = [0]
    kvec = a._kvec

    def counting(s: int, n: int, x: np.ndarray) -> np.ndarray:
        calls[0] += 1
        return kvec(s, n, x)

    monkeypatch.setattr(a, "_kvec", counting)
    for k in range(1500):
        a.predict(X[k])
        a.update(X[k], Y[k])
        b.update(X[k], Y[k])
    # the update's kernel row and solve came from the prediction, except after a split (the
    # sample goes to a fresh child) or where the leaf it is routed to is outside the top K
    assert calls[0] < (a.num_leaves - 1) + 0.05 * 1500, (calls[0], a.num_leaves)
    sa, sb = a.state_dict(), b.state_dict()
    for k in sa:
        if k == "checksum":
            continue
        if sa[k].is_floating_point():
            assert torch.allclose(sa[k], sb[k], rtol=1e-10, atol=1e-12), k
        else:
            assert torch.equal(sa[k], sb[k]), k
    # a prediction at another x (or a changed model) is not reused
    a.predict(X[0] + 0.5)
    calls[0] = 0
    a.update(X[1], Y[1])
    assert calls[0] >= 1


def test_batched_uniform_draws_equal_sequential_draws() -> None:
    m1, m2 = LoGGP(2, 1, seed=7), LoGGP(2, 1, seed=7)
    m1._uniform()
    m2._uniform()
    got = m1._uniforms(2500)  # crosses the 1,024-entry pool twice
    ref = np.array([m2._uniform() for _ in range(2500)])
    assert np.array_equal(got, ref)
    assert int(m1.rng_idx[0]) == int(m2.rng_idx[0]) and torch.equal(m1.rng_pool, m2.rng_pool)
    assert m1._uniform() == m2._uniform()


@pytest.mark.skipif(not _blas.AVAILABLE, reason="needs scipy's BLAS/LAPACK capsules")
def test_potrf_and_potri_on_slot_blocks_match_numpy() -> None:
    rng = np.random.default_rng(0)
    n, lda = 37, 50
    A = rng.standard_normal((n, n))
    K = A @ A.T + n * np.eye(n)
    S = np.full((lda, lda), 7.0)
    S[:n, :n] = K
    assert _blas.potrf_lower(S.ctypes.data, lda, n) == 0
    Lref = np.linalg.cholesky(K)
    assert np.abs(np.tril(S[:n, :n]) - Lref).max() < 1e-12
    assert np.array_equal(np.triu(S[:n, :n], 1), np.triu(K, 1)) and (S[n:] == 7.0).all()  # rest untouched
    T = np.zeros((lda, lda))
    T[:n, :n] = Lref
    assert _blas.potri_lower(T.ctypes.data, lda, n) == 0
    Ki = np.tril(T[:n, :n])
    assert np.abs(Ki + np.tril(Ki, -1).T - np.linalg.inv(K)).max() < 1e-12
    B = -np.eye(3)
    assert _blas.potrf_lower(B.ctypes.data, 3, 3) != 0  # not positive definite


def test_spread_step_proposes_with_the_gradient_and_refactorises_on_the_next_update() -> None:
    """adaptation.spread: update k computes eq. (7) and the iRprop- rule, update k + 1 refactorises at
    the proposed values on the leaf's data by then (one sample more) and commits."""
    X, Y = _stream(60, seed=8)
    kw = {"n_bar": 100, "lengthscale": [0.5, 0.4], "signal_std": [0.8, 0.9], "noise_std": 0.2, "hyper_update": "rprop"}
    m = LoGGP(2, 2, adaptation=HyperAdaptation(outputs="cycle", init_step=0.05, spread=True), **kw)  # type: ignore[arg-type]
    ref = LoGGP(2, 2, adaptation=HyperAdaptation(outputs="cycle", init_step=0.05), **kw)  # type: ignore[arg-type]
    m.hyper_update = ref.hyper_update = None
    m.update(X[:40], Y[:40])
    ref.update(X[:41], Y[:41])
    m.hyper_update = ref.hyper_update = "rprop"
    before = m.state_dict()
    m.update(X[40], Y[40])  # 41 samples: proposal for output (41 % 2) = 1, nothing refactorised
    i = 1
    assert int(m.meta[7]) == 1 and int(m.meta[8]) == i
    for k in ("log_ls", "log_sf", "log_sn", "rp_step"):
        assert torch.equal(m.state_dict()[k], before[k]), k
    g = np.asarray(ref._lml_grad(0, i))  # gradient on the 41 samples the proposal saw
    th0 = np.concatenate([ref.log_ls[0, i].numpy(), [ref.log_sf[0, i].item(), ref.log_sn[0, i].item()]])
    m.update(X[41], Y[41])  # 42 samples: refactorise at the proposal, commit; no new proposal
    assert int(m.meta[7]) == 0
    th1 = np.concatenate([m.log_ls[0, i].numpy(), [m.log_sf[0, i].item(), m.log_sn[0, i].item()]])
    np.testing.assert_allclose(th1 - th0, 0.05 * np.sign(g), atol=1e-12)
    Xn = X[:42].numpy()
    ls, sf, sn = np.exp(th1[:2]), math.exp(th1[2]), math.exp(th1[3])
    D = (((Xn[:, None, :] - Xn[None, :, :]) / ls) ** 2).sum(-1)
    Lc = np.linalg.cholesky(sf**2 * np.exp(-0.5 * D) + sn**2 * np.eye(42))
    assert np.abs(np.tril(m.L[0, i, :42, :42].numpy()) - Lc).max() < 1e-10
    assert np.allclose(m.z[0, i, :42].numpy(), np.linalg.solve(Lc, Y[:42, i].numpy()), atol=1e-10)
    assert torch.equal(m.log_ls[0, 0], before["log_ls"][0, 0])  # the other output untouched


def test_spread_pending_step_is_dropped_by_a_split_and_survives_a_checkpoint() -> None:
    X, Y = _stream(1200, seed=9)
    m = LoGGP(2, 2, **_kw(spread=True, accept="improve"))  # type: ignore[arg-type]
    k, dropped = 0, 0
    while k < 1200:
        pend = int(m.meta[7])
        node = int(m.meta[9])
        m.update(X[k], Y[k])
        k += 1
        if pend and int(m.slot_node[pend - 1]) != node:
            dropped += 1  # its leaf was split: the pending proposal was not applied anywhere
        if k == 700:
            while not int(m.meta[7]):
                m.update(X[k], Y[k])
                k += 1
            buf = io.BytesIO()
            torch.save(m.state_dict(), buf)
            buf.seek(0)
            c = LoGGP(2, 2, **_kw(spread=True, accept="improve"))  # type: ignore[arg-type]
            c.load_state_dict(torch.load(buf, weights_only=True))
            start = k
    assert dropped > 0
    for j in range(start, 1200):
        c.update(X[j], Y[j])
    sa, sb = m.state_dict(), c.state_dict()
    assert all(torch.equal(sa[key], sb[key]) for key in sa)
    # a checkpoint of the previous layout (5 counters, no pending buffer, no checksum) loads
    src = LoGGP(2, 2, initial_slots=64, **_kw())  # type: ignore[arg-type]
    src.update(X[:300], Y[:300])
    assert int(src.meta[5]) == 0 and int(src.meta[7]) == 0
    old = {key: v.clone() for key, v in src.state_dict().items() if key not in ("hyper_pend", "checksum")}
    old["meta"] = old["meta"][:5].clone()
    c2 = LoGGP(2, 2, **_kw())  # type: ignore[arg-type]
    c2.load_state_dict(old)
    assert torch.equal(c2.predict(X[:20])[0], src.predict(X[:20])[0])
    c2.update(X[300:400], Y[300:400])
    src.update(X[300:400], Y[300:400])
    assert torch.equal(c2.predict(X[:20])[0], src.predict(X[:20])[0])
