"""Faults and latency cliffs: atomic splits on extreme finite inputs, bounded and continuous
aggregation where many leaves overlap, shallow trees on monotone inputs, validated transactional
checkpoint loading, deep copy and pickle."""

from __future__ import annotations

import copy
import math
import pickle
import warnings

import numpy as np
import pytest
import torch

from rehyb_torch.loggp import HyperAdaptation, LoGGP

F64 = torch.float64


def _sd(m: LoGGP) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in m.state_dict().items()}


def _same_sd(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)


def _oracle_K(X: np.ndarray, ls: np.ndarray, sf2: float, sn2: float) -> np.ndarray:
    """SE kernel matrix by explicit differences (exp(-inf) = 0 for overflowing distances)."""
    with np.errstate(over="ignore"):
        D = ((X[:, None, :] - X[None, :, :]) / ls) ** 2
        K = sf2 * np.exp(-0.5 * D.sum(-1))
    return K + sn2 * np.eye(X.shape[0])


def _check_factors(m: LoGGP) -> None:
    """Every leaf's stored factor equals a fresh Cholesky of the oracle kernel matrix."""
    total = 0
    for leaf in m.leaf_ids():
        e = m.export_leaf(leaf)
        n = e["X"].shape[0]
        total += n
        for i in range(m.output_dim):
            K = _oracle_K(e["X"].numpy(), np.exp(e["log_lengthscale"][i].numpy()), math.exp(2 * float(e["log_signal_std"][i])), math.exp(2 * float(e["log_noise_std"][i])))
            Lc = np.linalg.cholesky(K)
            assert np.allclose(e["L"][i].numpy(), Lc, rtol=1e-9, atol=1e-9)
            assert np.allclose(e["z"][i].numpy(), np.linalg.solve(Lc, e["Y"][:, i].numpy()), rtol=1e-8, atol=1e-8)
    assert total == m.num_samples


def test_split_on_values_1e200_apart_completes_exactly() -> None:
    g = torch.Generator().manual_seed(0)
    X = torch.randn(60, 2, generator=g, dtype=F64)
    X[::2, 0] += 1e200
    Y = torch.randn(60, 1, generator=g, dtype=F64)
    m = LoGGP(2, 1, n_bar=10, overlap_ratio=0.1, noise_std=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        m.update(X, Y)
        assert m.num_samples == 60 and m.num_refused == 0 and m.num_leaves >= 4
        _check_factors(m)
        mu, var = m.predict(X)
    assert torch.isfinite(mu).all() and torch.isfinite(var).all()
    # the two clusters are 1e200 apart: a query near one cluster is not influenced by the other
    near = X[1] + 1e-3
    assert all(abs(float(m.export_leaf(leaf)["X"][:, 0].mean())) < 1e199 for leaf in m.active_leaves(near))


def test_split_with_lengthscale_1e_minus_160_matches_closed_form() -> None:
    """With l = 1e-160 distinct points are independent: K = (sf^2 + sn^2) I, so the posterior mean
    at a training point is sf^2 / (sf^2 + sn^2) * y there (the closed form is the oracle)."""
    g = torch.Generator().manual_seed(1)
    X = torch.randn(45, 3, generator=g, dtype=F64)
    Y = torch.randn(45, 2, generator=g, dtype=F64)
    sf, sn = 1.3, 0.4
    for hyp in (None, "rprop"):
        m = LoGGP(3, 2, n_bar=8, overlap_ratio=0.1, lengthscale=1e-160, signal_std=sf, noise_std=sn, hyper_update=hyp)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            m.update(X, Y)
            assert m.num_samples == 45 and m.num_refused == 0 and m.num_leaves >= 5
            mu, _ = m.predict(X)
            assert torch.isfinite(mu).all()
            if hyp is None:
                _check_factors(m)
                for leaf in m.leaf_ids():  # each leaf on its own data
                    e = m.export_leaf(leaf)
                    mu_l, _ = m.predict(e["X"], leaves=[leaf])
                    assert torch.allclose(mu_l, sf**2 / (sf**2 + sn**2) * e["Y"], atol=1e-12)


def test_failed_split_leaves_model_bit_identical_and_refuses_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(2)
    X = torch.randn(10, 2, generator=g, dtype=F64)
    Y = torch.randn(10, 1, generator=g, dtype=F64)
    m = LoGGP(2, 1, n_bar=10, overlap_ratio=0.1)
    m.update(X, Y)  # leaf full: the next sample triggers a split
    before = _sd(m)
    monkeypatch.setattr(m._be, "trial_factor", lambda K, y: None)  # every factorisation fails
    with pytest.warns(RuntimeWarning, match="refused"):
        m.update(X[0] + 0.1, Y[0])
    after = _sd(m)
    assert m.num_refused == 1 and m.num_samples == 10 and m.num_leaves == 1
    for k in ("meta", "checksum"):  # only the refused counter (and so the checksum) differs
        after.pop(k), before.pop(k)
    assert _same_sd(before, after)
    monkeypatch.undo()
    m.update(X[0] + 0.1, Y[0])
    assert m.num_samples == 11 and m.num_leaves == 2
    _check_factors(m)


def _depth(m: LoGGP, leaf: int) -> int:
    par = m.parent.tolist()
    d = 0
    while leaf != 0:
        leaf = par[leaf]
        d += 1
    return d


def test_monotone_time_input_keeps_tree_shallow_and_weights_unchanged() -> None:
    t = (torch.arange(3000, dtype=F64) * 0.005)[:, None]
    X = torch.cat([t, torch.sin(t)], 1)
    Y = torch.cos(3 * t) + 0.1 * t
    kw = {"n_bar": 10, "overlap_ratio": 0.1, "lengthscale": [0.3, 1.0], "noise_std": 0.05, "max_active_leaves": None}
    mb = LoGGP(2, 1, balance=True, **kw)  # type: ignore[arg-type]
    mu_ = LoGGP(2, 1, balance=False, **kw)  # type: ignore[arg-type]
    mb.update(X, Y)
    mu_.update(X, Y)
    nl = mb.num_leaves
    assert nl >= 300
    assert max(_depth(mb, leaf) for leaf in mb.leaf_ids()) <= 3 * math.log2(nl)
    assert mb.leaf_depths() == {leaf: _depth(mb, leaf) for leaf in mb.leaf_ids()}
    assert max(_depth(mu_, leaf) for leaf in mu_.leaf_ids()) >= nl // 4  # the chain it prevents
    # rotations preserve every leaf weight of eq. (9): same leaves and same predictions
    Xq = X[::37] + 0.001
    assert mb.leaf_ids() == mu_.leaf_ids()
    for x in Xq[:20]:
        wa, wb = mb.leaf_weights(x), mu_.leaf_weights(x)
        assert wa.keys() == wb.keys() and all(abs(wa[k] - wb[k]) < 1e-12 for k in wa)
    assert torch.allclose(mb.predict(Xq)[0], mu_.predict(Xq)[0], atol=1e-12)


def test_dense_point_prediction_is_bounded_and_sensible() -> None:
    """5,000 samples in a ball of radius ~1e-6 with wide ramps: hundreds of leaves overlap its
    centre; at most K are evaluated and the aggregate is the sample mean."""
    x0 = torch.tensor([0.3, -0.2], dtype=F64)
    g = torch.Generator().manual_seed(3)
    X = x0 + 1e-6 * torch.randn(5000, 2, generator=g, dtype=F64)
    Y = 1.0 + 0.1 * torch.randn(5000, 1, generator=g, dtype=F64)
    m = LoGGP(2, 1, n_bar=20, overlap_ratio=1.0, noise_std=0.1, max_active_leaves=8)
    m.update(X, Y)
    assert m.num_samples == 5000 and len(m.active_leaves(x0)) >= 200
    w = m._pred_weights(x0.numpy())
    assert len(w) <= 8
    mu, var = m.predict(x0)
    # each leaf is a GP at (nearly) one point with ~10-20 samples: its mean is close to the sample mean
    assert abs(float(mu) - float(Y.mean())) < 0.1 and float(var) < 0.01
    mb, _ = m.predict(x0.expand(6, 2))
    assert torch.allclose(mb[:, 0], mu.expand(6), atol=1e-12)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_one_point_leaf_keeps_a_window_instead_of_splitting(backend: str) -> None:
    """Exact duplicates beyond n_bar: one leaf holding the n_bar most recent samples (oracle:
    the closed-form GP posterior at n identical inputs), no tie between leaves, eq. (6) continuous."""
    x0 = torch.tensor([0.3, -0.2], dtype=F64)
    g = torch.Generator().manual_seed(3)
    Y = 1.0 + 0.1 * torch.randn(5000, 1, generator=g, dtype=F64)
    m = LoGGP(2, 1, n_bar=20, overlap_ratio=0.1, signal_std=1.0, noise_std=0.1, max_active_leaves=8, backend=backend)  # type: ignore[arg-type]
    m.update(x0.expand(5000, 2), Y)
    assert m.num_leaves == 1 and m.num_samples == 20 and m.num_discarded == 4980
    assert torch.equal(m.export_leaf(0)["Y"], Y[-20:])
    # K = sf2 11^T + sn2 I at n identical inputs: mu = sf2 sum(y) / (sn2 + n sf2), var = sf2 sn2 / (sn2 + n sf2)
    sf2, sn2, n = 1.0, 0.01, 20
    mu, var = m.predict(x0)
    assert abs(float(mu) - sf2 * float(Y[-20:].sum()) / (sn2 + n * sf2)) < 1e-10
    assert abs(float(var) - sf2 * sn2 / (sn2 + n * sf2)) < 1e-10
    for eps in (1e-9, 1e-12):
        assert abs(float(m.predict(x0 + eps)[0]) - float(mu)) < 1e-8
        assert abs(float(m.predict(x0 - eps)[0]) - float(mu)) < 1e-8
    # a different input reaching the full one-point leaf still splits it
    x1 = x0 + torch.tensor([0.5, 0.0], dtype=F64)
    m.update(x1, torch.tensor([3.0], dtype=F64))
    assert m.num_leaves == 2 and m.num_samples == 21 and m.num_discarded == 4980
    inner = [i for i in range(int(m.meta[0])) if int(m.child[i, 0]) >= 0]
    assert all(float(m.overlap[i]) > 0 for i in inner)  # eq. (6) stays a ramp at duplicate inputs


def test_top_k_aggregation_is_continuous_at_split_boundaries() -> None:
    """eq. (6)/(9) continuity with a truncation that bites (K = 2): at every ramp edge and cut
    value the prediction changes by O(eps) across x_j -+ eps."""
    g = torch.Generator().manual_seed(4)
    X = torch.rand(400, 2, generator=g, dtype=F64) * 4 - 2
    Y = torch.sin(X[:, :1] * 2) * torch.cos(X[:, 1:])
    m = LoGGP(2, 1, n_bar=15, overlap_ratio=0.4, lengthscale=0.7, noise_std=0.05, max_active_leaves=2)
    m.update(X, Y)
    ids = [i for i in range(int(m.meta[0])) if int(m.child[i, 0]) >= 0]
    assert len(ids) >= 20
    eps = 1e-9
    worst, n_trunc = 0.0, 0
    for k, i in enumerate(ids):
        j, s, o = int(m.split_dim[i]), float(m.split_val[i]), float(m.overlap[i])
        for c in (s - o / 2, s, s + o / 2):
            x = X[k % X.shape[0]].clone()
            x[j] = c
            lo, hi = x.clone(), x.clone()
            lo[j] -= eps
            hi[j] += eps
            n_trunc += len(m.active_leaves(x)) > 2
            worst = max(worst, float((m.predict(hi)[0] - m.predict(lo)[0]).abs().max()))
    assert n_trunc > 0  # the truncation was exercised
    assert worst < 1e-6
    # single-point and batched paths apply the same truncation
    Xq = torch.rand(50, 2, generator=g, dtype=F64) * 4 - 2
    mb = m.predict(Xq)[0]
    ms = torch.stack([m.predict(x)[0] for x in Xq])
    assert torch.allclose(mb, ms, atol=1e-12)


def _trained(seed: int = 0, n: int = 150) -> tuple[LoGGP, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, 3, generator=g, dtype=F64)
    Y = torch.stack([X[:, 0].sin(), X[:, 1] * X[:, 2]], 1)
    m = LoGGP(3, 2, n_bar=20, overlap_ratio=0.2, hyper_update="rprop", seed=seed)
    m.update(X, Y)
    return m, torch.randn(9, 3, generator=g, dtype=F64)


def _reseal(m: LoGGP, sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Recompute the checksum of a tampered checkpoint (so the structural checks are tested)."""
    sd = dict(sd)
    sd["checksum"] = torch.tensor([m._crc(sd[k]) for k in m._checksum_names()], dtype=torch.int64)
    return sd


def test_corrupted_checkpoints_are_rejected_and_model_is_bit_identical() -> None:
    src, _ = _trained(0, 200)
    good = src.state_dict()
    tgt, Xq = _trained(1, 120)
    before = _sd(tgt)
    mu0 = tgt.predict(Xq)[0]
    cases: list[tuple[str, dict[str, torch.Tensor]]] = []
    # 4 KiB of flipped bytes in X (caught by the checksum)
    flipped = {k: v.clone() for k, v in good.items()}
    raw = flipped["X"].view(-1).view(torch.uint8)
    raw[1000:5096] ^= 0x5A
    cases.append(("checksum", flipped))
    nan_y = {k: v.clone() for k, v in good.items()}
    nan_y["Y"][:] = float("nan")
    cases.append(("NaN", _reseal(src, nan_y)))
    cyc = {k: v.clone() for k, v in good.items()}
    inner = int(torch.nonzero(cyc["child"][:, 0] >= 0)[-1])
    cyc["child"][inner, 0] = 0  # points back at the root: predict would loop forever
    cases.append(("cycle|children|parent", _reseal(src, cyc)))
    bad_slot = {k: v.clone() for k, v in good.items()}
    leaf = src.leaf_ids()[1]
    bad_slot["node_slot"][leaf] = bad_slot["node_slot"][src.leaf_ids()[0]]
    cases.append(("slot", _reseal(src, bad_slot)))
    bad_cnt = {k: v.clone() for k, v in good.items()}
    bad_cnt["count"][0] += 1
    cases.append(("counts", _reseal(src, bad_cnt)))
    bad_L = {k: v.clone() for k, v in good.items()}
    bad_L["z"][0, 0, 3] += 0.5
    cases.append(("reproduce", _reseal(src, bad_L)))
    bad_cache = {k: v.clone() for k, v in good.items()}
    bad_cache["sf2"][0, 0] *= 1.01
    cases.append(("sf2", _reseal(src, bad_cache)))
    short = {k: v.clone() for k, v in good.items()}
    short["X"] = short["X"][:, :10]
    cases.append(("n_bar", _reseal(src, short)))
    missing = {k: v for k, v in good.items() if k != "L"}
    cases.append(("missing", missing))
    for msg, sd in cases:
        with pytest.raises(ValueError, match=msg):
            tgt.load_state_dict(sd)
        assert _same_sd(before, _sd(tgt)), msg
        assert torch.equal(tgt.predict(Xq)[0], mu0), msg
    # the good checkpoint loads (any capacity) and reproduces the source bit for bit
    tgt.load_state_dict(good)
    assert torch.equal(tgt.predict(Xq)[0], src.predict(Xq)[0])
    # a legacy checkpoint (no checksum, 4-entry meta) still loads
    legacy = {k: v.clone() for k, v in good.items() if k != "checksum"}
    legacy["meta"] = legacy["meta"][:4]
    m3, _ = _trained(2, 30)
    m3.load_state_dict(legacy)
    assert torch.equal(m3.predict(Xq)[0], src.predict(Xq)[0])


def test_deepcopy_and_pickle_reproduce_predictions_and_futures() -> None:
    m, Xq = _trained(3, 100)
    c = copy.deepcopy(m)
    p = pickle.loads(pickle.dumps(m))
    for other in (c, p):
        assert torch.equal(other.predict(Xq)[0], m.predict(Xq)[0])
    g = torch.Generator().manual_seed(9)
    Xn = torch.randn(60, 3, generator=g, dtype=F64)
    Yn = torch.randn(60, 2, generator=g, dtype=F64)
    for mm in (m, c, p):
        mm.update(Xn, Yn)
    sa = m.state_dict()
    for other in (c, p):
        assert _same_sd(sa, other.state_dict())  # same random draws, same tree, same factors
    # the copies are independent
    c.update(Xn[:5], Yn[:5])
    assert c.num_samples == m.num_samples + 5


def test_hyper_schedule_cycle_steps_one_output_per_update() -> None:
    g = torch.Generator().manual_seed(5)
    X = torch.randn(30, 2, generator=g, dtype=F64)
    Y = torch.randn(30, 2, generator=g, dtype=F64)
    m = LoGGP(2, 2, n_bar=50, hyper_update="rprop", adaptation=HyperAdaptation(outputs="cycle", every=2))
    m.update(X[:9], Y[:9])
    changed = []
    for k in range(9, 13):
        before = m.log_ls[0].clone()
        m.update(X[k], Y[k])
        changed.append([bool((m.log_ls[0, i] != before[i]).any()) for i in range(2)])
    # leaf counts 10..13: steps at even counts only, alternating the output
    assert changed == [[False, True], [False, False], [True, False], [False, False]]
    _check_factors(m)
    with pytest.raises(ValueError, match="outputs"):
        HyperAdaptation(outputs="some")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_active_leaves"):
        LoGGP(2, 2, max_active_leaves=0)


@pytest.mark.parametrize(("kw", "name"), [({"init_step": 0.5}, "init_step"), ({"step_bounds": (0.0, 0.1)}, "step_bounds"),
                                         ({"lr": -1.0}, "lr"), ({"noise_min": 0.0}, "noise_min"), ({"box": (2.0, 3.0)}, "box"),
                                         ({"every": 0}, "every"), ({"min_samples": 1}, "min_samples"),
                                         ({"prior_std": float("nan")}, "prior_std"), ({"accept": "maybe"}, "accept"),
                                         ({"learn_noise": "no"}, "learn_noise")])
def test_hyper_adaptation_rejects_bad_settings_by_name(kw: dict[str, object], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        HyperAdaptation(**kw)  # type: ignore[arg-type]


def test_loggp_checks_its_adaptation_settings() -> None:
    with pytest.raises(ValueError, match="min_samples"):
        LoGGP(2, 1, n_bar=10, adaptation=HyperAdaptation(min_samples=11))
    with pytest.raises(TypeError, match="adaptation"):
        LoGGP(2, 1, adaptation={"prior_std": 0.1})  # type: ignore[arg-type]
    m = LoGGP(2, 1, n_bar=10, hyper_update="rprop", adaptation=HyperAdaptation(box=(0.5, 2.0), noise_min=0.08))
    # the box and the noise floor are the bounds of the adapted log-hyperparameters
    assert torch.allclose(m.theta_hi[0, :2] - m.init_log_ls[0], torch.full((2,), math.log(2.0), dtype=F64))
    assert math.isclose(float(m.theta_lo[0, 3]), math.log(0.08))  # above 0.5 x sigma_n = 0.05


@pytest.mark.parametrize("hyp", ["rprop", "sgd"])
@pytest.mark.parametrize("spread", [False, True])
def test_learn_noise_false_keeps_every_leaf_noise_and_steps_the_rest(hyp: str, spread: bool) -> None:
    g = torch.Generator().manual_seed(9)
    X = torch.rand(400, 2, generator=g, dtype=F64)
    Y = torch.cat([torch.sin(5 * X[:, :1]), X[:, 1:] ** 2], 1) + 0.05 * torch.randn(400, 2, generator=g, dtype=F64)
    kw = {"n_bar": 30, "overlap_ratio": 0.2, "lengthscale": 0.4, "noise_std": [0.3, 0.02], "hyper_update": hyp}
    moved = {}
    for learn in (True, False):
        ad = HyperAdaptation(learn_noise=learn, spread=spread, lr=1e-2, noise_min=1e-3)
        m = LoGGP(2, 2, adaptation=ad, **kw)  # type: ignore[arg-type]
        m.update(X, Y)
        used = int(m.meta[1])
        assert m.num_leaves > 4
        d_sn = (m.log_sn[:used] - m.init_log_sn).abs().max()
        d_ls = (m.log_ls[:used] - m.init_log_ls).abs().max()
        moved[learn] = (float(d_sn), float(d_ls))
        if not learn:
            assert torch.equal(m.log_sn[:used], m.init_log_sn.expand(used, 2))  # exactly
            if hyp == "rprop":  # no gradient, so neither a step size change nor a memory
                assert torch.all(m.rp_step[:used, :, 3] == ad.init_step) and torch.all(m.rp_prev[:used, :, 3] == 0)
        _check_factors(m)  # factors consistent with the (partly) adapted values
    assert moved[True][0] > 1e-3 and moved[False][1] > 1e-3  # the noise moves when learned; lengthscales always


def test_hyper_prior_adds_gaussian_log_prior_gradient() -> None:
    """prior_std = tau: the step uses grad LML (eq. (7)) - (theta~ - theta~_0) / tau^2."""
    g = torch.Generator().manual_seed(6)
    X = torch.randn(25, 2, generator=g, dtype=F64)
    Y = torch.randn(25, 2, generator=g, dtype=F64)
    tau, lr = 0.3, 1e-3
    m = LoGGP(2, 2, n_bar=50, lengthscale=[0.8, 1.2], signal_std=[1.0, 0.7], noise_std=0.2, adaptation=HyperAdaptation(lr=lr, prior_std=tau))
    m.update(X, Y)
    m.hyper_update = "sgd"
    a = m._a
    a["log_ls"][0] += np.array([[0.2, -0.1], [0.05, 0.15]])  # away from the prior mean
    m._sync_derived(0)
    assert m._refactor(0)
    th0 = np.concatenate([m.init_log_ls.numpy(), m.init_log_sf.numpy()[:, None], m.init_log_sn.numpy()[:, None]], 1)
    th = np.concatenate([a["log_ls"][0], a["log_sf"][0][:, None], a["log_sn"][0][:, None]], 1)
    grad = np.stack([m._lml_grad(0, i) for i in range(2)])
    expect = np.clip(th + lr * (grad - (th - th0) / tau**2), m.theta_lo.numpy(), m.theta_hi.numpy())
    assert m._hyper_step(0)
    got = np.concatenate([a["log_ls"][0], a["log_sf"][0][:, None], a["log_sn"][0][:, None]], 1)
    assert np.allclose(got, expect, rtol=0, atol=1e-12)
    _check_factors(m)


def test_torch_backend_matches_numpy_with_new_options() -> None:
    """Cycle schedule, prior, top-K truncation, rotations and duplicate inputs: both backends
    build the same tree and factors and predict the same."""
    g = torch.Generator().manual_seed(0)
    t = (torch.arange(600, dtype=F64) * 0.01)[:, None]
    X = torch.cat([t, torch.sin(3 * t), torch.randn(600, 1, generator=g, dtype=F64)], 1)
    X[100:140] = X[100]  # duplicates
    Y = torch.cat([torch.sin(X[:, :1]), X[:, 1:2] * X[:, 2:3]], 1)
    kw = {"n_bar": 15, "overlap_ratio": 0.3, "hyper_update": "rprop", "adaptation": HyperAdaptation(outputs="cycle", prior_std=0.3), "max_active_leaves": 3, "aggregation": "gpoe"}
    mn = LoGGP(3, 2, backend="numpy", **kw)  # type: ignore[arg-type]
    mt = LoGGP(3, 2, backend="torch", **kw)  # type: ignore[arg-type]
    mn.update(X, Y)
    mt.update(X, Y)
    assert mn.num_leaves >= 30 and mn.leaf_ids() == mt.leaf_ids()
    sa, sb = mn.state_dict(), mt.state_dict()
    for k in sa:
        if k == "checksum":
            continue
        ok = torch.allclose(sa[k], sb[k], atol=1e-9, rtol=1e-9) if sa[k].is_floating_point() else torch.equal(sa[k], sb[k])
        assert ok, k
    Xq = X[::7] + 0.003
    assert torch.allclose(mn.predict(Xq)[0], mt.predict(Xq)[0], atol=1e-10)
    assert torch.allclose(mn.predict(Xq[3])[0], mt.predict(Xq[3])[0], atol=1e-10)
