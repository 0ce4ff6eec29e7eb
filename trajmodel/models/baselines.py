"""The baselines of the STA-LSTM and CS-LSTM tables, each as its reference code builds it (spec 4).

- ``cv``: constant velocity on the same samples: the displacement between the last two history points
  (0.2 s apart) repeated over the horizon. No parameters.
- ``physics-notebook``: the physics row of the STA-LSTM table as its notebook computed it (spec 4.6): raw 10 Hz
  test tracks, 0.1 s steps, 5 steps, feet. Scored by :func:`trajmodel.evaluate.physics_notebook_rmse`, not on
  batches; as a module it is the same constant-velocity rule.
- ``naive-lstm`` (VTP@a74b48f:LSTM_onecar, spec 4.2): the target's last encoder state -> decoder. Neighbours unused.
- ``sa-lstm`` (VTP@a74b48f:S_LSTM, spec 4.3): spatial attention over the last encoder states of the 39 grid cells
  and the target (no temporal attention, empty cells not masked).
- ``cs-lstm`` (spec 4.1/4.5): CS-LSTM unimodal, convolutional social pooling, MSE; as the STA-LSTM authors ran it.
- ``cs-lstm-m`` (spec 4.1): CS-LSTM(M): maneuver heads, decoder conditioned on the maneuver one-hots, MSE
  pre-training then NLL + maneuver BCE (5 + 3 epochs in the reference); at test time 6 maneuver-conditioned
  Gaussians, RMSE from the most likely one, NLL of the mixture. 194,954 parameters.
The reference's output layer Linear(128, 5) is kept where it had one (only mu_x, mu_y enter the MSE).
"""

from __future__ import annotations

import torch
from torch import nn

from trajmodel.data import Batch
from trajmodel.losses import maneuver_loss, masked_mse, masked_nll, mixture_nll_per_step
from trajmodel.models.common import (
    EMB, ENC, ConvSocialPooling, Decoder, Encoder, Output, TrajectoryModel, attention_pool, grid_slots,
    output_activation, scatter_grid,
)


class ConstantVelocity(TrajectoryModel):
    name = "cv"
    default_epochs = 0

    def forward(self, batch: Batch) -> Output:
        v = batch.hist[-1] - batch.hist[-2]  # ft per 0.2 s
        k = torch.arange(1, self.out_length + 1, dtype=v.dtype, device=v.device)
        return Output(pred=batch.hist[-1][None] + k[:, None, None] * v[None])


class PhysicsNotebook(ConstantVelocity):
    name = "physics-notebook"
    notebook_protocol = True


class NaiveLSTM(TrajectoryModel):
    name = "naive-lstm"

    def __init__(self, out_length: int = 5) -> None:
        super().__init__(out_length)
        self.encoder = Encoder()
        self.decoder = Decoder(ENC, out_length, 5)

    def forward(self, batch: Batch) -> Output:
        _, h = self.encoder(batch.hist)
        return Output(pred=self.decoder(h)[..., :2])


class SALSTM(TrajectoryModel):
    name = "sa-lstm"

    def __init__(self, out_length: int = 5) -> None:
        super().__init__(out_length)
        self.encoder = Encoder()
        self.pre4att = nn.Linear(ENC, 1)
        self.decoder = Decoder(ENC, out_length, 5)

    def forward(self, batch: Batch) -> Output:
        _, h0 = self.encoder(batch.hist)
        _, hn = self.encoder(batch.nbrs)
        slots = torch.cat([grid_slots(scatter_grid(batch.mask, hn)), h0[:, None]], 1)  # (B, 40, 64)
        enc, beta = attention_pool(self.pre4att, slots)
        return Output(pred=self.decoder(enc)[..., :2], attention={"spatial": beta})


class CSLSTM(TrajectoryModel):
    """CS-LSTM; ``maneuvers=True`` is CS-LSTM(M). Layer names follow nachiket92/conv-social-pooling model.py."""

    name = "cs-lstm"
    use_maneuvers = False

    def __init__(self, out_length: int = 5, pretrain_epochs: int | None = None) -> None:
        super().__init__(out_length)
        self.pretrain_epochs = pretrain_epochs
        self.encoder = Encoder()
        self.dyn_emb = nn.Linear(ENC, EMB)
        self.social = ConvSocialPooling()
        self.act = nn.LeakyReLU(0.1)
        enc_size = ConvSocialPooling.out_size + EMB  # 112
        if self.use_maneuvers:
            self.op_lat = nn.Linear(enc_size, 3)
            self.op_lon = nn.Linear(enc_size, 2)
            enc_size += 5
        self.decoder = Decoder(enc_size, out_length, 5)

    def encode(self, batch: Batch) -> torch.Tensor:
        _, h = self.encoder(batch.hist)
        _, hn = self.encoder(batch.nbrs)
        soc = self.social(scatter_grid(batch.mask, hn))
        return torch.cat([soc, self.act(self.dyn_emb(h))], 1)

    def forward(self, batch: Batch) -> Output:
        return Output(pred=output_activation(self.decoder(self.encode(batch))))


class CSLSTMManeuver(CSLSTM):
    name = "cs-lstm-m"
    use_maneuvers = True
    probabilistic = True
    default_epochs = 8  # 5 MSE pre-training + 3 NLL (spec 6)

    def _pretraining(self, epoch: int, total_epochs: int) -> bool:
        pre = self.pretrain_epochs
        if pre is None:  # the reference's 5 of 8, scaled to the run's length; at least one NLL epoch
            pre = min(round(total_epochs * 5 / 8), total_epochs - 1) if total_epochs > 1 else 0
        return epoch < pre

    def objective(self, epoch: int, total_epochs: int) -> str:
        return "mse" if self._pretraining(epoch, total_epochs) else "nll+bce"

    def forward(self, batch: Batch) -> Output:
        """Training-time decode, conditioned on the true maneuvers (reference model.py L109-113)."""
        enc = self.encode(batch)
        lat_pred = torch.softmax(self.op_lat(enc), -1)
        lon_pred = torch.softmax(self.op_lon(enc), -1)
        pred = output_activation(self.decoder(torch.cat([enc, batch.lat, batch.lon], 1)))
        return Output(pred=pred, lat=lat_pred, lon=lon_pred)

    def loss(self, batch: Batch, epoch: int, total_epochs: int) -> torch.Tensor:
        out = self(batch)
        if self._pretraining(epoch, total_epochs):
            return masked_mse(out.pred[..., :2], batch.fut, batch.op_mask)
        return masked_nll(out.pred, batch.fut, batch.op_mask) + maneuver_loss(out.lat, out.lon, batch.lat, batch.lon)

    def modes(self, batch: Batch) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor, torch.Tensor]:
        """The 6 maneuver-conditioned predictions in the reference order index = lon * 3 + lat, and
        (lat_pred, lon_pred, weights (B, 6))."""
        enc = self.encode(batch)
        lat_pred = torch.softmax(self.op_lat(enc), -1)
        lon_pred = torch.softmax(self.op_lon(enc), -1)
        eye3, eye2 = torch.eye(3, device=enc.device), torch.eye(2, device=enc.device)
        preds = []
        for k in range(2):
            for l in range(3):
                cond = torch.cat([enc, eye3[l].expand(enc.shape[0], 3), eye2[k].expand(enc.shape[0], 2)], 1)
                preds.append(output_activation(self.decoder(cond)))
        weights = (lon_pred[:, :, None] * lat_pred[:, None, :]).reshape(-1, 6)
        return preds, lat_pred, lon_pred, weights

    def predict(self, batch: Batch) -> Output:
        """The most likely maneuver's mean (evaluate.py L69-77); ``attention`` stays empty."""
        preds, lat_pred, lon_pred, _ = self.modes(batch)
        best = lon_pred.argmax(1) * 3 + lat_pred.argmax(1)  # (B,)
        stacked = torch.stack(preds, 0)  # (6, T, B, 5)
        pred = stacked[best, :, torch.arange(best.shape[0])].permute(1, 0, 2)
        return Output(pred=pred, lat=lat_pred, lon=lon_pred)

    def nll_per_step(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        preds, _, _, weights = self.modes(batch)
        return mixture_nll_per_step(preds, weights, batch.fut, batch.op_mask)
