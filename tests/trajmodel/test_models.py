from __future__ import annotations

import pytest
import torch

from trajmodel.data import open_split
from trajmodel.models import MODELS, UnknownModel, build_model, count_parameters

LEARNED = ["hybrid", "sta-lstm", "cs-lstm", "cs-lstm-m", "sa-lstm", "naive-lstm"]


@pytest.fixture(scope="module")
def batch(sim_warehouse_master):
    data, _ = open_split(sim_warehouse_master, "train")
    return data.batch(torch.arange(0, len(data), 97)[:48])


def test_reference_parameter_counts():
    # spec 4.4 (STA-LSTM, used parameters) and 4.1 (CS-LSTM(M)), computed from the reference layer sizes
    assert count_parameters(build_model("sta-lstm")) == 124_835
    assert count_parameters(build_model("cs-lstm-m")) == 194_954
    assert count_parameters(build_model("cv")) == 0


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("steps", [5, 25])
def test_forward_shapes(name, steps, batch):
    model = build_model(name, steps)
    out = model.predict(batch)
    b = batch.size
    assert out.pred.shape[:2] == (steps, b) and out.pred.shape[2] in (2, 5)
    assert torch.isfinite(out.pred).all()
    if name in ("sta-lstm", "hybrid"):
        nn_ = batch.nbrs.shape[1]
        assert out.attention["temporal"].shape == (b, 16)
        assert out.attention["nbr_temporal"].shape == (nn_, 16)
        assert out.attention["spatial"].shape == (b, 40)
        assert torch.allclose(out.attention["spatial"].sum(1), torch.ones(b), atol=1e-5)
    if name == "sa-lstm":
        assert out.attention["spatial"].shape == (b, 40)


def test_sta_lstm_spatial_attention_unmasked_by_default(batch):
    torch.manual_seed(0)
    model = build_model("sta-lstm")
    beta = model(batch).attention["spatial"]
    empty = torch.cat([~batch.mask[..., 0].permute(0, 2, 1).reshape(batch.size, -1), torch.zeros(batch.size, 1, dtype=torch.bool)], 1)
    assert (beta[empty] > 0).all()  # reference: empty cells get exp(bias) weight
    masked = build_model("sta-lstm", mask_empty=True)
    masked.load_state_dict(model.state_dict())
    assert (masked(batch).attention["spatial"][empty] == 0).all()


def test_hybrid_options_and_zero_neighbours(batch):
    for grid in ("flatten", "conv", "attn"):
        for pool in ("last", "mean", "attn"):
            out = build_model("hybrid", grid=grid, pool=pool, share_transformer=grid != "conv")(batch)
            assert out.pred.shape == (5, batch.size, 2)
    lonely = type(batch)(**{**batch.__dict__, "nbrs": batch.nbrs[:, :0], "mask": torch.zeros_like(batch.mask)})
    for name in LEARNED:
        assert torch.isfinite(build_model(name).predict(lonely).pred).all()
    with pytest.raises(ValueError, match="grid must be"):
        build_model("hybrid", grid="pyramid")


def test_unknown_model_name():
    with pytest.raises(UnknownModel, match="unknown model 'transformer-xl'; choose one of: hybrid, sta-lstm"):
        build_model("transformer-xl")


def test_cv_extrapolates_the_last_displacement(batch):
    out = build_model("cv").predict(batch).pred
    v = batch.hist[-1] - batch.hist[-2]
    assert torch.allclose(out[2], 3 * v)


@pytest.mark.parametrize("name", LEARNED)
def test_overfits_one_batch(name, batch):
    torch.manual_seed(0)
    model = build_model(name)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for step in range(150):
        loss = model.loss(batch, epoch=0, total_epochs=1)  # cs-lstm-m: MSE pre-training phase
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10)
        opt.step()
    assert float(loss) < 0.02 * first, (name, first, float(loss))


def test_cs_lstm_m_nll_phase_and_modes(batch):
    model = build_model("cs-lstm-m")
    assert model._pretraining(4, 8) and not model._pretraining(5, 8)  # the reference's 5 + 3
    nll = model.loss(batch, epoch=7, total_epochs=8)
    assert torch.isfinite(nll)
    preds, lat, lon, w = model.modes(batch)
    assert len(preds) == 6 and torch.allclose(w.sum(1), torch.ones(batch.size), atol=1e-5)
    s, c = model.nll_per_step(batch)
    assert s.shape == (5,) and torch.equal(c, batch.op_mask[..., 0].sum(1))


def test_an_option_a_model_does_not_take_is_named_not_a_type_error():
    with pytest.raises(UnknownModel, match=r"model 'sta-lstm' has no option 'hidden'; its options: mask_empty"):
        build_model("sta-lstm", hidden=16)
    with pytest.raises(UnknownModel, match=r"model 'cv' has no option 'pool'; its options: none"):
        build_model("cv", pool="attn")
    assert build_model("hybrid", pool="mean", layers=1) is not None  # the options it documents still build
