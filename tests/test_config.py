"""Strict config loading: unknown keys and wrong types are errors naming the key; overrides are typed."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from wamcore.config import ConfigError, apply_overrides, from_dict, load_config, to_dict


@dataclass
class Inner:
    size: tuple[int, int] = (224, 448)
    offsets: tuple[int, ...] = (-3, 0, 4, 8)
    mode: Literal["distill", "concat", "off"] = "distill"
    weights: str | None = None


@dataclass
class Outer:
    name: str = "x"
    lr: float = 2e-4
    steps: int | None = None
    inner: Inner = field(default_factory=Inner)


def test_fixed_length_tuple_values_are_coerced_in_order():
    cfg = from_dict(Outer, {"inner": {"size": [256, 512], "offsets": [0, 8]}})
    assert cfg.inner.size == (256, 512)
    assert cfg.inner.offsets == (0, 8)
    with pytest.raises(ConfigError, match=r"inner.size: expected 2 items"):
        from_dict(Outer, {"inner": {"size": [1, 2, 3]}})


def test_unknown_key_names_the_full_path_and_allowed_keys(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("inner:\n  sizes: [1, 2]\n")
    with pytest.raises(ConfigError) as exc:
        load_config(Outer, path)
    msg = str(exc.value)
    assert str(path) in msg and "inner.sizes" in msg and "size" in msg


def test_wrong_types_and_literals_are_rejected():
    with pytest.raises(ConfigError, match=r"lr: expected a number"):
        from_dict(Outer, {"lr": "fast"})
    with pytest.raises(ConfigError, match=r"inner.mode: expected one of"):
        from_dict(Outer, {"inner": {"mode": "both"}})
    with pytest.raises(ConfigError, match=r"steps"):
        from_dict(Outer, {"steps": True})


def test_overrides_parse_yaml_values_and_reach_nested_sections(tmp_path):
    path = tmp_path / "exp.yaml"
    path.write_text("name: base\ninner:\n  mode: off\n")
    cfg = load_config(Outer, path, ["lr=1e-3", "steps=10", "inner.weights=/w.pth", "inner.offsets=[0,4,8]"])
    assert cfg.lr == 1e-3 and cfg.steps == 10
    assert cfg.inner.weights == "/w.pth" and cfg.inner.offsets == (0, 4, 8)
    with pytest.raises(ConfigError, match=r"inner.typo"):
        load_config(Outer, path, ["inner.typo=1"])
    with pytest.raises(ConfigError, match=r"not of the form"):
        apply_overrides({}, ["lr"])


def test_to_dict_round_trips():
    cfg = from_dict(Outer, {"inner": {"size": [8, 16]}, "steps": 3})
    assert from_dict(Outer, to_dict(cfg)) == cfg


# ---- the train section's numeric ranges, through the real `wam-train run` ------------------------------------
@pytest.mark.parametrize("sets, key, valid", [
    (("train.lr=-1", "train.min_lr=-2"), "train.lr", "> 0"),
    (("train.lr=0",), "train.lr", "> 0"),
    (("train.lr=.nan",), "train.lr", "> 0"),
    (("train.min_lr=-1e-6",), "train.min_lr", "0 <= min_lr <= lr"),
    (("train.lr=1e-4", "train.min_lr=1e-3"), "train.min_lr", "0 <= min_lr <= lr"),
    (("train.weight_decay=-0.1",), "train.weight_decay", ">= 0"),
    (("train.warmup_fraction=1.5",), "train.warmup_fraction", "[0, 1)"),
    (("train.grad_clip=0",), "train.grad_clip", "> 0 or null"),
    (("train.betas=[0.9, 1.0]",), "train.betas", "[0, 1)"),
    (("train.checkpoint_every=-1",), "train.checkpoint_every", ">= 0"),
    (("train.keep_checkpoints=-1",), "train.keep_checkpoints", ">= 0"),
])
def test_run_refuses_a_train_value_out_of_range_naming_the_key_and_the_range(tmp_path, sets, key, valid):
    """`--set train.lr=-1 --set train.min_lr=-2` passed the config check and failed inside torch naming no key:
    each numeric train field is checked against its range, and the one line names the key and that range."""
    from click.testing import CliRunner

    from latentwam.cli import main as train_cli

    repo = Path(__file__).resolve().parents[1]
    args = ["run", "--config", str(repo / "configs/demo.yaml"), "--cache", str(tmp_path / "none.zarr"), "--out",
            str(tmp_path / "run")]
    r = CliRunner().invoke(train_cli, [*args, *(a for s in sets for a in ("--set", s))], prog_name="wam-train")
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wam-train: error: ") and f" {key}: " in lines[0], r.stderr
    assert valid in lines[0], lines[0]
    assert not (tmp_path / "run").exists()
