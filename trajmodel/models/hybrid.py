"""The seed paper's model: Transformer-augmented STA-LSTM (Raskoti & Li, arXiv 2412.13419, sections 3-4).

What the paper states, and what this module does with it:
- Target and neighbours: 16 history points (3 s at 0.2 s; the paper's "T = 15" counts steps, the reference
  loader gives 16 points, spec section 10 item 7) embedded (size 32) and encoded by an LSTM (hidden 64),
  giving H (16, N, 64) for the target and S for the neighbours. The paper writes one LSTMEnc for both; shared.
- A Transformer encoder layer (8 heads, feed-forward 512, d_model 64) over each sequence's 16 time steps:
  Z = TransEnc(H), Z_nbrs = TransEnc(S). The paper writes one TransEnc for both; shared by default
  (``share_transformer=False`` gives the neighbours their own).
- Masked scatter of the neighbour encodings into the (B, 3, 13, 64) grid (soc_enc).
- Concat(Z, soc_enc) -> LSTM decoder (hidden 128) -> Linear(128, 2), 5 steps of (x, y), MSE, Adam 1e-3.

Where the paper is silent, the choices (each an option; the alternatives were tried, see the README/report):
- ``pool``, how a 16-step sequence becomes one 64-vector: ``"last"`` (default) the Transformer output at the
  current step t, which attends to all 16 steps (its attention row is the temporal weight figure); ``"mean"``
  the mean over the 16 outputs; ``"attn"`` STA-LSTM's additive attention pooling.
- ``grid``, how soc_enc (B, 3, 13, 64) is combined with Z: ``"flatten"`` the literal Concat of the paper's
  algorithm (Z ++ flattened 39 x 64 cells = 2,560 inputs to the decoder); ``"conv"`` CS-LSTM's convolutional
  social pooling (80 features; soc_enc is CS-LSTM's name for that tensor); ``"attn"`` (default) STA-LSTM's
  spatial attention over the 39 cells plus the target, with empty cells masked (the paper's M marks "vehicle
  presence"), concatenated with Z (128 inputs), which also yields the spatial weights for the figures.
- ``pos_enc`` False: no positional encoding before the Transformer (the paper names none; the LSTM states it
  attends over already carry their order); True adds the sinusoidal encoding of the 16 steps.
- ``dropout`` 0.0 in the Transformer layer (short training runs; torch's default 0.1 is the alternative),
  ``layers`` 1 Transformer layer (MIAT, the authors' follow-up, used 1; spec 4.7), post-norm as torch's default.
What we chose, and how: the defaults above (pool "last", grid "attn", no positional encoding, dropout 0, 1 layer)
were the validation winner of ``trajmodel ablate`` (trajmodel/ablation.py: each choice changed alone, selected on
the best validation MSE only) in its first run (1 seed, 67 s per variant, pre-noise data). Rerun 2026-12-16 on
the demo data with the measurement-error model (data_version 42a195b6a7a6fd0d, simulator 2.0), 2 seeds, 167 s of
CPU training per run (``trajmodel ablate --seeds 2 --budget 50 --test-every 4``): best validation MSE (ft^2), mean
[the two seeds] pos_enc on 2.39 [2.48, 2.31], dropout 0.1 2.46 [2.44, 2.47], base 2.57 [2.52, 2.61], grid conv
2.68 [3.11, 2.26], pool mean 6.6, pool attn 10.3, grid flatten 11.5, layers 2 88.3. The nominal winner is pos_enc
on, by 0.17 ft^2 over the base; with two seeds that is not beyond seed noise (one-sided Welch t-test p = 0.13),
and the budget is wall time on a shared machine, so the pos_enc runs saw more samples (67-73 k) than the base runs
(48-65 k). ``trajmodel ablate``'s selection rule (trajmodel.ablation.select_variant) therefore keeps the base as
the validation winner, and the defaults stay; ``--option pos_enc=true`` gives the alternative. Runs that short rank how fast a variant starts to learn
more than what it can learn; ``trajmodel ablate --budget 0 --recipe reference`` (a GPU) is the full check.
Speed, same maths: with pool "last" only the step-t query of the last Transformer layer is computed (keys and
values from all 16 steps), which is exactly the step-t row of the full layer at about 1/16 of its query,
attention-output and feed-forward cost; the shared LSTMEnc (and the shared TransEnc) run once over the target and
neighbour sequences together. tests/trajmodel/test_hybrid_fast.py checks outputs, weights and gradients against
the plain computation for every option.
Attention returned: ``temporal`` (B, 16) the target's step-t query over its 16 steps (mean over heads) or the
pooling weights when ``pool="attn"``; ``nbr_temporal`` (Nn, 16) the same for neighbours; ``spatial`` (B, 40) in
STA-LSTM's slot order (j = cell * 3 + lane, 39 = target) when ``grid="attn"``.
"""

from __future__ import annotations

import torch
from torch import nn

from trajmodel.data import Batch
from trajmodel.models.common import (
    ENC, ConvSocialPooling, Decoder, Encoder, Output, TrajectoryModel, attention_pool, cell_occupied, grid_slots, scatter_grid,
)


def sinusoid(length: int, d: int) -> torch.Tensor:
    """(length, d) the Transformer's sinusoidal positional encoding (Vaswani et al. 2017, section 3.5)."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-torch.log(torch.tensor(10000.0)) / d))
    pe = torch.zeros(length, d)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
    return pe


class TransformerLayer(nn.Module):
    """One post-norm Transformer encoder layer (self-attention, ReLU feed-forward) that also returns its
    attention weights, averaged over heads.

    ``last_only``: only the output at the last step (the current step t) is computed, (N, 1, d), with that
    query's weights (N, 1, L). Keys and values still come from all L steps, so this is exactly the last row of
    the full layer (every position of a post-norm layer is computed from its own query and all keys), at about
    1/L of the query, attention-output and feed-forward cost. ``need_weights=False`` returns None as weights."""

    def __init__(self, d: int = ENC, heads: int = 8, ff: int = 512, dropout: float = 0.0) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ff, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, last_only: bool = False, need_weights: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        q = x[:, -1:] if last_only else x
        a, w = self.attn(q, x, x, need_weights=need_weights, average_attn_weights=True)
        if w is None and need_weights:
            # torch's fast path (eval mode without grad, q is x) returns no weights for an empty batch (N = 0, e.g. a
            # batch of neighbour-free samples); the weights of no sequence are an empty (0, Lq, L) tensor
            w = x.new_zeros(x.shape[0], q.shape[1], x.shape[1])
        q = self.norm1(q + self.drop(a))
        return self.norm2(q + self.drop(self.ff(q))), w


class TransformerEncoder(nn.Module):
    def __init__(self, layers: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.ModuleList(TransformerLayer(dropout=dropout) for _ in range(layers))

    def forward(self, x: torch.Tensor, last_only: bool = False, need_weights: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(N, L, d) -> the last layer's outputs and weights: (N, L, d) and (N, L, L), or with ``last_only``
        (N, 1, d) and (N, 1, L) (earlier layers compute every step: the last layer attends over all of them)."""
        w = None
        for i, layer in enumerate(self.layers):
            last = i == len(self.layers) - 1
            x, w = layer(x, last_only=last_only and last, need_weights=need_weights and last)
        return x, w


class HybridSTALSTM(TrajectoryModel):
    name = "hybrid"
    default_epochs = 50  # the paper: 50 epochs (section 4)

    def __init__(self, out_length: int = 5, pool: str = "last", grid: str = "attn", layers: int = 1,
                 dropout: float = 0.0, share_transformer: bool = True, pos_enc: bool = False) -> None:
        super().__init__(out_length)
        if pool not in ("last", "mean", "attn"):
            raise ValueError(f"hybrid: pool must be last, mean or attn, not {pool!r}")
        if grid not in ("flatten", "conv", "attn"):
            raise ValueError(f"hybrid: grid must be flatten, conv or attn, not {grid!r}")
        self.pool, self.grid = pool, grid
        # sinusoidal positional encoding of the 16 history steps, added before the Transformer (not a parameter,
        # not in the state dict); off: the LSTM states already carry the order
        self.register_buffer("pos", sinusoid(16, ENC) if pos_enc else None, persistent=False)
        self.encoder = Encoder()  # LSTMEnc, shared by target and neighbours
        self.trans = TransformerEncoder(layers, dropout)  # TransEnc over the 16 time steps
        self.trans_nbr = self.trans if share_transformer else TransformerEncoder(layers, dropout)
        if pool == "attn":
            self.pool_att = nn.Linear(ENC, 1)
        if grid == "conv":
            self.social = ConvSocialPooling()
            soc_size = ConvSocialPooling.out_size
        elif grid == "attn":
            self.spatial_att = nn.Linear(ENC, 1)
            soc_size = ENC
        else:
            soc_size = 39 * ENC
        self.decoder = Decoder(ENC + soc_size, out_length, 2)

    def _temporal(self, trans: TransformerEncoder, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """LSTM states (16, N, 64) -> TransEnc -> one 64-vector per sequence (N, 64) and its temporal weights
        (N, 16). pool "last" computes only the Transformer's step-t output (its last layer, see TransformerLayer)."""
        x = h.transpose(0, 1)  # (N, 16, 64)
        if self.pos is not None:
            x = x + self.pos
        if self.pool == "last":
            z, w = trans(x, last_only=True)
            return z[:, 0], w[:, 0]
        if self.pool == "mean":
            z, w = trans(x)
            return z.mean(1), w.mean(1)
        z, _ = trans(x, need_weights=False)
        return attention_pool(self.pool_att, z)

    def forward(self, batch: Batch) -> Output:
        # temporal representation: LSTMEnc then TransEnc, for the target and for every neighbour; the shared
        # encoder (and the shared Transformer) run once over the target and neighbour sequences together
        b = batch.size
        h, _ = self.encoder(torch.cat([batch.hist, batch.nbrs], 1))  # (16, B + Nn, 64)
        if self.trans_nbr is self.trans:
            z_all, alpha_all = self._temporal(self.trans, h)
            z_t, alpha_t, z_n, alpha_n = z_all[:b], alpha_all[:b], z_all[b:], alpha_all[b:]
        else:
            z_t, alpha_t = self._temporal(self.trans, h[:, :b])
            z_n, alpha_n = self._temporal(self.trans_nbr, h[:, b:])

        # spatial representation: masked scatter into the 3x13 grid, then reduce it
        soc = scatter_grid(batch.mask, z_n)  # (B, 3, 13, 64)
        attention = {"temporal": alpha_t, "nbr_temporal": alpha_n}
        if self.grid == "flatten":
            soc_enc = soc.reshape(soc.shape[0], -1)
        elif self.grid == "conv":
            soc_enc = self.social(soc)
        else:
            slots = torch.cat([grid_slots(soc), z_t[:, None]], 1)  # (B, 40, 64), STA-LSTM's slot order
            occupied = torch.cat([cell_occupied(batch.mask), torch.ones_like(slots[:, :1, 0], dtype=torch.bool)], 1)
            e = self.spatial_att(torch.tanh(slots)).squeeze(-1).masked_fill(~occupied, float("-inf"))
            beta = torch.softmax(e, 1)
            soc_enc = torch.relu(torch.einsum("bl,bld->bd", beta, slots))
            attention["spatial"] = beta

        # decoder: Concat(Z, soc_enc) -> LSTM(., 128) -> Linear(128, 2), repeated over the horizon
        pred = self.decoder(torch.cat([z_t, soc_enc], dim=1))
        return Output(pred=pred, attention=attention)
