"""Training and evaluation losses of the reference code (spec 5). Positions in feet, so MSE is in ft^2 and
NLL is per ft^2 (ln 2 pi = 1.8379 included, the HEAD formula of nachiket92/conv-social-pooling@d1abe19:utils.py)."""

from __future__ import annotations

import torch

LN_2PI = 1.8379


def masked_mse(pred: torch.Tensor, fut: torch.Tensor, op_mask: torch.Tensor) -> torch.Tensor:
    """Mean squared Euclidean error (ft^2) over the future steps that exist; pred/fut (T, B, 2)."""
    err = ((pred - fut) ** 2).sum(-1)  # (T, B)
    m = op_mask[..., 0]
    return (err * m).sum() / m.sum().clamp(min=1)


def gaussian_nll(pred: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    """Per (step, sample) NLL of a bivariate Gaussian ``pred`` (T, B, 5) = [mu_x, mu_y, 1/s_x, 1/s_y, rho]."""
    mu_x, mu_y, sig_x, sig_y, rho = pred.unbind(-1)
    dx, dy = fut[..., 0] - mu_x, fut[..., 1] - mu_y
    ohr = 1.0 / (1.0 - rho**2)
    return (0.5 * ohr * (sig_x**2 * dx**2 + sig_y**2 * dy**2 - 2 * rho * sig_x * sig_y * dx * dy)
            - torch.log(sig_x * sig_y * torch.sqrt(ohr)) + LN_2PI)


def masked_nll(pred: torch.Tensor, fut: torch.Tensor, op_mask: torch.Tensor) -> torch.Tensor:
    """Mean NLL over existing future steps (maskedNLL, spec 5)."""
    m = op_mask[..., 0]
    return (gaussian_nll(pred, fut) * m).sum() / m.sum().clamp(min=1)


def mixture_nll(preds: list[torch.Tensor], weights: torch.Tensor, fut: torch.Tensor) -> torch.Tensor:
    """Per (step, sample) NLL (T, B) of a mixture of maneuver-conditioned Gaussians.

    ``preds``: one (T, B, 5) per mode; ``weights`` (B, modes) mode probabilities. The reference's multimodal
    branch (maskedNLLTest, utils.py L199) still carries the pre-fix 0.5/rho typo; this uses the corrected
    formula of its unimodal branch for every mode (spec 5, item 10 of section 10).
    """
    log_p = torch.stack([-gaussian_nll(p, fut) for p in preds], dim=-1)  # (T, B, modes)
    return -torch.logsumexp(log_p + torch.log(weights.clamp(min=1e-12))[None], dim=-1)


def mixture_nll_per_step(preds: list[torch.Tensor], weights: torch.Tensor, fut: torch.Tensor, op_mask: torch.Tensor):
    """Sum over samples and count of :func:`mixture_nll` over the existing future steps, per step."""
    m = op_mask[..., 0]
    return (mixture_nll(preds, weights, fut) * m).sum(1), m.sum(1)


def maneuver_loss(lat_pred, lon_pred, lat, lon) -> torch.Tensor:
    """BCE of the softmax maneuver outputs against the one-hot labels (train.py L40, L94)."""
    bce = torch.nn.functional.binary_cross_entropy
    return bce(lat_pred, lat) + bce(lon_pred, lon)
