"""Strict config loading: unknown keys and wrong types are errors naming the key; overrides are typed."""

from __future__ import annotations

from dataclasses import dataclass, field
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
