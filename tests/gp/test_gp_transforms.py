"""Input scaling as a module (rehyb_torch.gp.transforms.AffineInput) and the models that use it.

Oracles: the closed form (x - offset) / scale in numpy; the models' outputs before the move
(the transform replaces loose buffers with the same arithmetic, so predictions are bit-identical
to a hand-scaled input); checkpoints of the earlier layout (own ``input_scale`` buffers).
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from rehyb_torch.gp._state import CRC_KEY, _crc_entry
from rehyb_torch.gp.transforms import AffineInput

F64 = torch.float64


def test_forward_inverse_and_slice_match_the_closed_form() -> None:
    g = torch.Generator().manual_seed(0)
    s = torch.rand(5, generator=g, dtype=F64) + 0.1
    o = torch.randn(5, generator=g, dtype=F64)
    t = AffineInput(5, s, o)
    x = torch.randn(7, 5, generator=g, dtype=F64)
    ref = (x.numpy() - o.numpy()) / s.numpy()
    assert np.array_equal(t(x).numpy(), ref)
    torch.testing.assert_close(t.inverse(t(x)), x, rtol=1e-14, atol=1e-14)
    assert np.array_equal(t(x[:, 1:3], slice(1, 3)).numpy(), ref[:, 1:3])
    # zero offset: exactly x / scale
    t0 = AffineInput(5, s)
    assert torch.equal(t0(x), x / s)


@pytest.mark.parametrize(("kw", "match"), [
    ({"scale": [1.0, 0.0, 1.0]}, "input_scale"),
    ({"scale": [1.0, float("nan"), 1.0]}, "input_scale"),
    ({"scale": [1.0, 1.0]}, "input_scale"),
    ({"offset": [0.0, float("inf"), 0.0]}, "input_offset"),
    ({"scale": [1.0, -2.0, 1.0], "name": "gp"}, "gp_scale"),
])
def test_bad_arguments_are_named(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        AffineInput(3, **kw)
    with pytest.raises(ValueError, match="dim"):
        AffineInput(0)


def test_state_dict_weights_only_to_and_validated_load() -> None:
    t = AffineInput(3, [1.0, 2.0, 4.0], [0.5, 0.0, -1.0])
    buf = io.BytesIO()
    torch.save(t.state_dict(), buf)
    buf.seek(0)
    t2 = AffineInput(3)
    t2.load_state_dict(torch.load(buf, weights_only=True))
    assert torch.equal(t2.scale, t.scale) and torch.equal(t2.offset, t.offset)
    t32 = AffineInput(3, [1.0, 2.0, 4.0]).to(torch.float32)
    assert t32.scale.dtype == torch.float32 and t32(torch.ones(3)).dtype == torch.float32
    bad = {"scale": torch.tensor([1.0, -1.0, 1.0], dtype=F64), "offset": torch.zeros(3, dtype=F64)}
    before = t2.state_dict()
    with pytest.raises(ValueError, match="scale"):
        t2.load_state_dict(bad)
    assert all(torch.equal(before[k], v) for k, v in t2.state_dict().items())


def _legacy(sd: dict, renamed: dict[str, str], crc_prefixes: list[str], absent: tuple[str, ...] = ()) -> dict:
    """The state_dict as the earlier layout wrote it: own buffers under the old names (``absent``
    keys did not exist), CRC entries over those keys (the same CRC-32 function the package writes)."""
    back = {new: old for old, new in renamed.items()}
    out = {back.get(k, k): v.clone() for k, v in sd.items() if k.rsplit(".", 1)[-1] != CRC_KEY and k not in absent}
    for p in crc_prefixes:
        out[p + CRC_KEY] = _crc_entry(out, p)
    return out


def _learner():
    from rehyb_torch.control.online_learning import OnlineResidualLearner
    from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink

    scale = torch.tensor([1.0, 1.0, 2.0, 2.0, 5.0, 5.0, 6.0], dtype=F64)
    L = OnlineResidualLearner(PlanarTwoLink(), 2, input_scale=scale, input_offset=0.1 * torch.ones(7, dtype=F64),
                              accel_feature="reference", n_bar=20, seed=1)
    rng = np.random.default_rng(0)
    for k in range(60):
        q, qd, qdd = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        L.observe(q, qd, qdd, 0.02 * k, np.sin(q) + 0.3 * qd, qdd_ref=qdd)
    return L


def test_residual_learner_scales_through_the_module_and_loads_the_earlier_layout() -> None:
    from rehyb_torch.control.online_learning import OnlineResidualLearner
    from rehyb_torch.dynamics.planar_two_link import PlanarTwoLink

    L = _learner()
    x = L.features([0.2, -0.1], [0.3, 0.0], [0.1, 0.2], 0.5)
    raw = torch.tensor([0.2, -0.1, 0.3, 0.0, 0.1, 0.2, 0.5], dtype=F64)
    assert torch.equal(x, (raw - 0.1) / torch.tensor([1.0, 1.0, 2.0, 2.0, 5.0, 5.0, 6.0], dtype=F64))
    mu = L.feedforward([0.2, -0.1], [0.3, 0.0], 0.5, [0.1, 0.2])
    sd = L.state_dict()
    assert "input_transform.scale" in sd and "input_scale" not in sd
    old = _legacy(sd, OnlineResidualLearner._renamed_state, [""])
    assert "input_scale" in old and "input_transform.scale" not in old
    L2 = OnlineResidualLearner(PlanarTwoLink(), 2, accel_feature="reference", n_bar=20, seed=1)
    L2.load_state_dict(old)
    assert torch.equal(L2.input_scale, L.input_scale) and torch.equal(L2.input_offset, L.input_offset)
    assert torch.equal(L2.feedforward([0.2, -0.1], [0.3, 0.0], 0.5, [0.1, 0.2]), mu)
    # an earlier-layout checkpoint with a flipped scale fails its own CRC: rejected, nothing changes
    old["input_scale"] = old["input_scale"].clone()
    old["input_scale"][2] = 2.5
    L3 = OnlineResidualLearner(PlanarTwoLink(), 2, accel_feature="reference", n_bar=20, seed=1)
    before = {k: v.clone() for k, v in L3.state_dict().items()}
    with pytest.raises(ValueError, match="CRC"):
        L3.load_state_dict(old)
    assert all(torch.equal(before[k], v) for k, v in L3.state_dict().items())
    with pytest.raises(ValueError, match="not both"):
        OnlineResidualLearner(PlanarTwoLink(), 2, input_transform=AffineInput(7), input_scale=torch.ones(7))
    with pytest.raises(ValueError, match="dimension 7"):
        OnlineResidualLearner(PlanarTwoLink(), 2, input_transform=AffineInput(5))


def test_stimulation_map_loads_the_earlier_layout() -> None:
    from rehyb_torch.fes import OnlineStimulationMap, RecruitmentCurveMap

    cal = RecruitmentCurveMap()
    m = OnlineStimulationMap(cal, n_bar=20, seed=0)
    for k in range(40):
        q, qd, stim, t = 0.5 + 0.01 * k, 0.1, 20.0 + 0.5 * k, 0.1 * k
        m.update(q, qd, stim, t, 0.05 * stim + 0.1 * q)
    x = m._features(*(torch.tensor(v, dtype=F64) for v in (0.7, 0.1, 30.0, 2.0)))
    assert torch.equal(x, torch.tensor([[0.7, 0.1, 30.0, 2.0]], dtype=F64) / torch.tensor([0.5, 5.0, 40.0, 20.0], dtype=F64))
    pred = m.predict(torch.tensor([0.7, 0.6], dtype=F64), 0.1, 30.0, 2.0)[0]
    old = _legacy(m.state_dict(), OnlineStimulationMap._renamed_state, [""], absent=("input_transform.offset",))
    assert "input_scale" in old and not any(k.startswith("input_transform") for k in old)
    m2 = OnlineStimulationMap(cal, n_bar=20, seed=0)
    m2.load_state_dict(old)
    assert torch.equal(m2.input_scale, m.input_scale)
    assert torch.equal(m2.predict(torch.tensor([0.7, 0.6], dtype=F64), 0.1, 30.0, 2.0)[0], pred)
