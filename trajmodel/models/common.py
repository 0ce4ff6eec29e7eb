"""Pieces shared by the models: the model interface, the reference front end, attention block, social grid.

Every model maps a :class:`trajmodel.data.Batch` (feet, time-major) to an :class:`Output`:
``pred`` (T, B, 2) predicted future positions relative to the target's position at t, in feet, or (T, B, 5)
``[mu_x, mu_y, 1/sigma_x, 1/sigma_y, rho]`` for the probabilistic CS-LSTM(M) (spec 4.1: the exp outputs are inverse
standard deviations); ``attention`` maps a name to its weights (see each model); ``lat``/``lon`` maneuver
probabilities where the model predicts them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from trajmodel.data import Batch
from trajmodel.losses import masked_mse

EMB, ENC, DEC = 32, 64, 128  # input embedding, encoder hidden, decoder hidden (spec 4; seed paper section 3)


@dataclass
class Output:
    pred: torch.Tensor
    attention: dict[str, torch.Tensor] = field(default_factory=dict)
    lat: torch.Tensor | None = None
    lon: torch.Tensor | None = None


class TrajectoryModel(nn.Module):
    """Base class: ``forward(batch) -> Output``; ``loss`` is the training objective (masked MSE by default)."""

    name = "?"
    probabilistic = False
    default_epochs = 10  # STA-LSTM and its baselines: 10 epochs (spec 6)

    def __init__(self, out_length: int = 5) -> None:
        super().__init__()
        self.out_length = out_length

    def loss(self, batch: Batch, epoch: int, total_epochs: int) -> torch.Tensor:
        return masked_mse(self(batch).pred[..., :2], batch.fut, batch.op_mask)

    def objective(self, epoch: int, total_epochs: int) -> str:
        """Name of the loss ``loss`` computes in this epoch; validation losses are comparable (early stopping,
        best checkpoint) only within one objective."""
        return "mse"

    def predict(self, batch: Batch) -> Output:
        """What evaluation scores: ``pred[..., :2]`` is the point prediction (feet)."""
        return self(batch)


class Encoder(nn.Module):
    """The reference front end: Linear(2, 32) + LeakyReLU(0.1), then LSTM(32, 64); shared by target and
    neighbours. Returns all hidden states (16, N, 64) and the last one (N, 64)."""

    def __init__(self) -> None:
        super().__init__()
        self.ip_emb = nn.Linear(2, EMB)
        self.enc_lstm = nn.LSTM(EMB, ENC, 1)
        self.act = nn.LeakyReLU(0.1)

    def forward(self, seq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out, (h, _) = self.enc_lstm(self.act(self.ip_emb(seq)))
        return out, h[-1]


class Decoder(nn.Module):
    """The reference decoder: the encoding repeated T times -> LSTM(in, 128) -> Linear(128, n_out); no
    teacher forcing. Returns (T, B, n_out)."""

    def __init__(self, in_size: int, out_length: int, n_out: int = 2) -> None:
        super().__init__()
        self.out_length = out_length
        self.dec_lstm = nn.LSTM(in_size, DEC)
        self.op = nn.Linear(DEC, n_out)

    def forward(self, enc: torch.Tensor) -> torch.Tensor:
        h, _ = self.dec_lstm(enc.unsqueeze(0).expand(self.out_length, *enc.shape))
        return self.op(h)


def attention_pool(pre4att: nn.Linear, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """STA-LSTM's attention block (spec 4.4): e = w.tanh(h) + b over L vectors of ``h`` (N, L, 64),
    a = softmax over L, result ReLU(sum_l a_l h_l) (N, 64); returns (result, a (N, L))."""
    a = torch.softmax(pre4att(torch.tanh(h)).squeeze(-1), dim=1)
    return torch.relu(torch.einsum("nl,nld->nd", a, h)), a


def scatter_grid(mask: torch.Tensor, nbr_enc: torch.Tensor) -> torch.Tensor:
    """Neighbour encodings (Nn, D) into their cells: (B, 3, 13, D), zeros where no kept neighbour."""
    b, lanes, cells, _ = mask.shape
    d = nbr_enc.shape[-1]
    m = mask[..., :1].expand(b, lanes, cells, d)
    return torch.zeros(m.shape, dtype=nbr_enc.dtype, device=nbr_enc.device).masked_scatter(m, nbr_enc)


def grid_slots(soc: torch.Tensor) -> torch.Tensor:
    """(B, 3, 13, D) -> (B, 39, D) in STA-LSTM's order: slot j = cell * 3 + lane (spec 4.4 step 3)."""
    return soc.permute(0, 2, 1, 3).reshape(soc.shape[0], -1, soc.shape[-1])


def cell_occupied(mask: torch.Tensor) -> torch.Tensor:
    """(B, 3, 13, 64) mask -> (B, 39) bool in slot order (cell * 3 + lane)."""
    return mask[..., 0].permute(0, 2, 1).reshape(mask.shape[0], -1)


class ConvSocialPooling(nn.Module):
    """CS-LSTM's convolutional social pooling (spec 4.1): (B, 3, 13, 64) -> Conv2d(64, 64, 3) -> LeakyReLU
    -> Conv2d(64, 16, (3, 1)) -> LeakyReLU -> MaxPool2d((2, 1), padding (1, 0)) -> (B, 80)."""

    out_size = 80

    def __init__(self, depth: int = ENC) -> None:
        super().__init__()
        self.soc_conv = nn.Conv2d(depth, 64, 3)
        self.conv_3x1 = nn.Conv2d(64, 16, (3, 1))
        self.pool = nn.MaxPool2d((2, 1), padding=(1, 0))
        self.act = nn.LeakyReLU(0.1)

    def forward(self, soc: torch.Tensor) -> torch.Tensor:
        x = soc.permute(0, 3, 2, 1)  # (B, 64, 13, 3) as the reference
        x = self.pool(self.act(self.conv_3x1(self.act(self.soc_conv(x)))))
        return x.reshape(x.shape[0], -1)


def output_activation(x: torch.Tensor) -> torch.Tensor:
    """(T, B, 5) raw -> [mu_x, mu_y, exp(.) = 1/sigma_x, exp(.) = 1/sigma_y, tanh(.) = rho] (spec 4.1)."""
    return torch.cat([x[..., :2], torch.exp(x[..., 2:4]), torch.tanh(x[..., 4:5])], dim=-1)
