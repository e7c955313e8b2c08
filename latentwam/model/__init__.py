"""The Latent-WAM model (paper §3): ``LatentWAM(ModelConfig)`` with ``forward(batch)`` and ``plan(batch)``."""

from .config import ModelConfig
from .errors import ModelInputError
from .latentwam import LatentWAM, build_model, check_current_index, ema_momentum
from .summary import format_summary, parameter_summary, summarize

__all__ = [
    "LatentWAM",
    "ModelConfig",
    "ModelInputError",
    "build_model",
    "check_current_index",
    "ema_momentum",
    "format_summary",
    "parameter_summary",
    "summarize",
]
