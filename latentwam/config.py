"""The experiment config: one YAML in configs/ = one ExperimentConfig. Each component owns its section's
dataclass (model: latentwam.model.config, loss: latentwam.losses, data: latentwam.data, train: latentwam.train)
and receives only that section.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from wamcore.config import load_config, to_dict

from latentwam.data import DataConfig
from latentwam.losses import LossConfig
from latentwam.model.config import ModelConfig
from latentwam.train import TrainConfig


@dataclass
class ExperimentConfig:
    name: str = "latentwam"
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


def load_experiment(path: str | Path | None, overrides: list[str] | tuple[str, ...] = ()) -> ExperimentConfig:
    return load_config(ExperimentConfig, path, overrides)


__all__ = ["ExperimentConfig", "load_experiment", "to_dict"]
