"""The Latent-WAM model (paper §3): ``LatentWAM(ModelConfig)`` with ``forward(batch)`` and ``plan(batch)``;
``ReleasedLatentWAM`` is the public release's architecture (``model.variant: released``), same interface."""

from .config import ModelConfig
from .errors import ModelInputError
from .batch_contract import check_current_index
from .latentwam import LatentWAM, LatentWAMModel, build_model
from .released import ReleasedLatentWAM
from .trainable import ema_momentum
from .summary import format_summary, parameter_summary, summarize

__all__ = [
    "LatentWAM",
    "LatentWAMModel",
    "ModelConfig",
    "ModelInputError",
    "ReleasedLatentWAM",
    "build_model",
    "check_current_index",
    "ema_momentum",
    "format_summary",
    "parameter_summary",
    "summarize",
]
