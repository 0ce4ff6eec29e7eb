"""The hybrid's fast path computes what the plain algorithm computes: TransEnc over all 16 steps of every target and
neighbour sequence, separately, then the step-t output (pool "last"), the mean, or attention pooling. The plain
version below uses the model's own modules with ``last_only=False`` and separate encoder calls; the fast path
(step-t query only in the last layer, one encoder call for targets and neighbours) must give the same outputs, the
same attention weights and the same gradients."""

from __future__ import annotations

import pytest
import torch

from trajmodel.data import open_split
from trajmodel.models import build_model
from trajmodel.models.common import attention_pool, cell_occupied, grid_slots, scatter_grid
from trajmodel.models.hybrid import TransformerLayer


@pytest.fixture(scope="module")
def batch(sim_warehouse_master):
    data, _ = open_split(sim_warehouse_master, "train")
    b = data.batch(torch.arange(0, len(data), 89)[:40])
    assert b.nbrs.shape[1] > 0
    return b


def plain_forward(model, batch):
    """The previous implementation: every step through every layer, targets and neighbours encoded apart."""

    def temporal(trans, seq):
        h, _ = model.encoder(seq)
        x = h.transpose(0, 1)
        if model.pos is not None:
            x = x + model.pos
        z, w = trans(x)  # (N, 16, 64), (N, 16, 16)
        if model.pool == "attn":
            return attention_pool(model.pool_att, z)
        if model.pool == "mean":
            return z.mean(1), w.mean(1)
        return z[:, -1], w[:, -1]

    z_t, alpha_t = temporal(model.trans, batch.hist)
    z_n, alpha_n = temporal(model.trans_nbr, batch.nbrs)
    soc = scatter_grid(batch.mask, z_n)
    attention = {"temporal": alpha_t, "nbr_temporal": alpha_n}
    if model.grid == "flatten":
        soc_enc = soc.reshape(soc.shape[0], -1)
    elif model.grid == "conv":
        soc_enc = model.social(soc)
    else:
        slots = torch.cat([grid_slots(soc), z_t[:, None]], 1)
        occupied = torch.cat([cell_occupied(batch.mask), torch.ones_like(slots[:, :1, 0], dtype=torch.bool)], 1)
        beta = torch.softmax(model.spatial_att(torch.tanh(slots)).squeeze(-1).masked_fill(~occupied, float("-inf")), 1)
        soc_enc = torch.relu(torch.einsum("bl,bld->bd", beta, slots))
        attention["spatial"] = beta
    return model.decoder(torch.cat([z_t, soc_enc], dim=1)), attention


def test_last_only_is_the_last_row_of_the_full_layer():
    torch.manual_seed(0)
    layer = TransformerLayer()
    x = torch.randn(7, 16, 64)
    full, w_full = layer(x)
    last, w_last = layer(x, last_only=True)
    assert last.shape == (7, 1, 64) and w_last.shape == (7, 1, 16)
    torch.testing.assert_close(last, full[:, -1:], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(w_last, w_full[:, -1:], rtol=1e-5, atol=1e-6)
    with torch.no_grad():  # eval mode, no grad, empty input: weights are an empty tensor, not None
        _, w_empty = layer.eval()(x[:0], last_only=True)
        assert w_empty.shape == (0, 1, 16)


@pytest.mark.parametrize("options", [
    {}, {"layers": 2}, {"pos_enc": True}, {"pool": "mean"}, {"pool": "attn"}, {"grid": "flatten"},
    {"grid": "conv", "share_transformer": False}, {"layers": 2, "share_transformer": False},
])
def test_fast_forward_equals_the_plain_algorithm(batch, options):
    torch.manual_seed(3)
    model = build_model("hybrid", **options)
    out = model(batch)
    pred, attention = plain_forward(model, batch)
    torch.testing.assert_close(out.pred, pred, rtol=1e-4, atol=1e-5)
    assert set(out.attention) == set(attention)
    for k in attention:
        torch.testing.assert_close(out.attention[k], attention[k], rtol=1e-4, atol=1e-6)
    # the same gradients: training follows the same path
    fast = torch.autograd.grad(out.pred.square().sum(), list(model.parameters()), allow_unused=True)
    plain = torch.autograd.grad(pred.square().sum(), list(model.parameters()), allow_unused=True)
    for g_fast, g_plain in zip(fast, plain):
        assert (g_fast is None) == (g_plain is None)
        if g_fast is not None:
            torch.testing.assert_close(g_fast, g_plain, rtol=1e-3, atol=1e-4)
