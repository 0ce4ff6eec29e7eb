"""The models, selectable by name. ``build_model(name, out_length, **options)``; ``MODELS`` lists them."""

from __future__ import annotations

import inspect

from trajmodel.models.baselines import CSLSTM, SALSTM, ConstantVelocity, CSLSTMManeuver, NaiveLSTM, PhysicsNotebook
from trajmodel.models.common import Output, TrajectoryModel
from trajmodel.models.hybrid import HybridSTALSTM
from trajmodel.models.sta_lstm import STALSTM

MODELS: dict[str, tuple[type[TrajectoryModel], str]] = {
    "hybrid": (HybridSTALSTM, "the seed paper's Transformer-augmented STA-LSTM (LSTM + Transformer encoders, 3x13 grid)"),
    "sta-lstm": (STALSTM, "STA-LSTM, faithful to VTP (shared attention vector, unmasked spatial attention)"),
    "cs-lstm": (CSLSTM, "CS-LSTM unimodal, MSE (as in the STA-LSTM table)"),
    "cs-lstm-m": (CSLSTMManeuver, "CS-LSTM(M): maneuver heads, MSE pre-training then NLL + BCE"),
    "sa-lstm": (SALSTM, "SA-LSTM: spatial attention over last encoder states"),
    "naive-lstm": (NaiveLSTM, "naive LSTM encoder-decoder, target history only"),
    "cv": (ConstantVelocity, "constant velocity from the last two history points (0.2 s), same samples"),
    "physics-notebook": (PhysicsNotebook, "STA-LSTM notebook's physics row: raw 10 Hz tracks, 0.1 s steps, feet"),
}


class UnknownModel(ValueError):
    pass


def model_options(name: str) -> list[str]:
    """The keyword options a model's constructor takes (besides out_length)."""
    params = inspect.signature(MODELS[name][0].__init__).parameters
    return [p for p, v in params.items()
            if p not in ("self", "out_length") and v.kind in (v.POSITIONAL_OR_KEYWORD, v.KEYWORD_ONLY)]


def build_model(name: str, out_length: int = 5, **options) -> TrajectoryModel:
    if name not in MODELS:
        raise UnknownModel(f"unknown model {name!r}; choose one of: {', '.join(MODELS)}")
    unknown = sorted(set(options) - set(model_options(name)))
    if unknown:
        known = ", ".join(model_options(name)) or "none"
        raise UnknownModel(f"model {name!r} has no option {', '.join(map(repr, unknown))}; its options: {known}")
    return MODELS[name][0](out_length=out_length, **options)


def count_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


__all__ = ["MODELS", "Output", "TrajectoryModel", "UnknownModel", "build_model", "count_parameters", "model_options"]
