"""NAVSIM scene filters and split files, read from YAML: the one reader that both the cache build (which
scenes to cache) and the trainer (which logs to hold out for validation) use.

* :func:`load_scene_filter` reads a scene-filter YAML (``_target_: navsim.common.dataclasses.SceneFilter``)
  into a :class:`SceneFilter`; Hydra keys are ignored, unknown keys are errors, and a filter must have a
  ``log_names`` or a ``tokens`` key (``null`` there selects all, as NAVSIM's all_scenes.yaml writes it).
* :func:`resolve_split` finds NAVSIM split ``NAME`` in a devkit checkout
  (``navsim/planning/script/config/common/train_test_split/NAME.yaml``: its ``data_split`` and the
  ``defaults: - scene_filter: X`` entry, then ``.../train_test_split/scene_filter/X.yaml``).

Errors are :class:`SceneFilterError` (a ``ValueError``) naming the file and what is wrong with it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import yaml

DEVKIT_ROOT_ENV = "NAVSIM_DEVKIT_ROOT"
#: Where a NAVSIM devkit checkout keeps its split files.
SPLIT_CONFIG_DIR = Path("navsim/planning/script/config/common/train_test_split")
#: Keys Hydra reads itself; they are not SceneFilter fields.
_HYDRA_KEYS = frozenset({"_target_", "_convert_", "_recursive_", "_partial_", "_args_"})


class SceneFilterError(ValueError):
    """A split or scene filter cannot be read: no devkit checkout, unknown split name, bad YAML, bad values.
    ``path`` names the file or folder; ``detail`` is the message without it."""

    def __init__(self, message: str, *, path: str | Path | None = None):
        super().__init__(f"{path}: {message}" if path is not None else message)
        self.path = str(path) if path is not None else None
        self.detail = message


@dataclass
class SceneFilter:
    """NAVSIM's SceneFilter (navsim/common/dataclasses.py), field for field.

    ``frame_interval=None`` becomes ``num_frames`` (non-overlapping windows), as in NAVSIM. The
    synthetic-scene fields of NAVSIM v2 are accepted and kept, but only original (first-stage) scenes are
    loaded from ``navsim_logs``.
    """

    num_history_frames: int = 4
    """Past + current frames; the current frame is window index num_history_frames - 1."""
    num_future_frames: int = 10
    frame_interval: int | None = None
    """Stride between window starts; None -> num_frames."""
    has_route: bool = True
    """Drop windows whose current frame has empty roadblock_ids."""
    max_scenes: int | None = None
    log_names: list[str] | None = None
    tokens: list[str] | None = None
    include_synthetic_scenes: bool = False
    all_mapping: Any = None
    synthetic_scene_tokens: list[str] | None = None
    reactive_synthetic_initial_tokens: list[str] | None = None
    non_reactive_synthetic_initial_tokens: list[str] | None = None

    def __post_init__(self) -> None:
        for name in ("num_history_frames", "num_future_frames"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                raise SceneFilterError(f"{name} must be an integer, got {getattr(self, name)!r}")
        if self.frame_interval is None:
            self.frame_interval = self.num_frames
        if isinstance(self.frame_interval, bool) or not isinstance(self.frame_interval, int):
            raise SceneFilterError(f"frame_interval must be an integer or null, got {self.frame_interval!r}")
        if self.num_history_frames < 1:
            raise SceneFilterError(f"num_history_frames must be >= 1, got {self.num_history_frames}")
        if self.num_future_frames < 0:
            raise SceneFilterError(f"num_future_frames must be >= 0, got {self.num_future_frames}")
        if self.frame_interval < 1:
            raise SceneFilterError(f"frame_interval must be >= 1, got {self.frame_interval}")
        if not isinstance(self.has_route, bool):
            raise SceneFilterError(f"has_route must be true or false, got {self.has_route!r}")
        if self.max_scenes is not None and (
            isinstance(self.max_scenes, bool) or not isinstance(self.max_scenes, int) or self.max_scenes < 1
        ):
            raise SceneFilterError(f"max_scenes must be null or an integer >= 1, got {self.max_scenes!r}")
        for name in ("log_names", "tokens", "synthetic_scene_tokens",
                     "reactive_synthetic_initial_tokens", "non_reactive_synthetic_initial_tokens"):
            self._check_string_list(name)

    def _check_string_list(self, name: str) -> None:
        value = getattr(self, name)
        if value is None:
            return
        if isinstance(value, str) or not isinstance(value, (list, tuple)):
            raise SceneFilterError(f"{name} must be a list or null, got {type(value).__name__}")
        bad = [v for v in value if not isinstance(v, str)]
        if bad:
            raise SceneFilterError(
                f"{name} must hold strings; got {bad[0]!r} ({type(bad[0]).__name__}): quote it in the YAML "
                "(an unquoted all-digit token is read as a number)"
            )
        setattr(self, name, list(value))

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def current_window_index(self) -> int:
        return self.num_history_frames - 1


def _read_yaml_mapping(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except FileNotFoundError as exc:
        raise SceneFilterError("split file not found", path=path) from exc
    except OSError as exc:
        raise SceneFilterError(f"cannot read split file: {exc.strerror or exc}", path=path) from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneFilterError(f"invalid YAML: {exc}", path=path) from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SceneFilterError(f"expected a mapping at the top level, got {type(data).__name__}", path=path)
    return data


def load_scene_filter(yaml_path: str | Path) -> SceneFilter:
    """A SceneFilter from NAVSIM's scene-filter YAML; Hydra keys are ignored, unknown keys are errors, and
    a filter with neither a ``log_names`` nor a ``tokens`` key (an empty file included) is an error."""
    path = Path(yaml_path)
    data = _read_yaml_mapping(path)
    target = data.get("_target_")
    if target is not None and not str(target).endswith("SceneFilter"):
        raise SceneFilterError(
            f"not a scene filter: _target_ is {target!r}, expected navsim.common.dataclasses.SceneFilter", path=path
        )
    known = {f.name for f in fields(SceneFilter)}
    values = {k: v for k, v in data.items() if k not in _HYDRA_KEYS}
    unknown = sorted(set(values) - known)
    if unknown:
        raise SceneFilterError(f"unknown scene filter key(s) {unknown}; allowed: {sorted(known)}", path=path)
    try:
        scene_filter = SceneFilter(**values)
    except SceneFilterError as exc:
        raise SceneFilterError(exc.detail, path=path) from exc
    if "log_names" not in values and "tokens" not in values:
        # An empty file (or a stray YAML) would otherwise select every log of the data split with default
        # values, held-out logs included. NAVSIM's own all-logs filter (all_scenes.yaml) writes the keys.
        raise SceneFilterError(
            "a scene filter must name logs or tokens: it has neither a log_names nor a tokens key"
            + (" (the file is empty)" if not values else "")
            + "; write `log_names: null` to select every log of the data split on purpose",
            path=path,
        )
    return scene_filter


def resolve_devkit_root(devkit_root: str | Path | None = None, *, hint: str = "") -> Path:
    """The NAVSIM devkit checkout: ``devkit_root`` or ``$NAVSIM_DEVKIT_ROOT``; must hold the split files.
    ``hint`` (e.g. "or pass --devkit-root") is appended to the error when neither is given."""
    if devkit_root is None or str(devkit_root) == "":
        env = os.environ.get(DEVKIT_ROOT_ENV)
        if not env:
            raise SceneFilterError(
                f"no NAVSIM devkit checkout: set ${DEVKIT_ROOT_ENV} (a clone of autonomousvision/navsim)"
                + (f" {hint}" if hint else "")
            )
        devkit_root = env
    root = Path(devkit_root).expanduser()
    if not root.is_dir():
        raise SceneFilterError("NAVSIM devkit checkout does not exist", path=root)
    if not (root / SPLIT_CONFIG_DIR).is_dir():
        raise SceneFilterError(f"not a NAVSIM devkit checkout: no {SPLIT_CONFIG_DIR}/ inside", path=root)
    return root


def available_splits(devkit_root: str | Path | None = None, *, hint: str = "") -> list[str]:
    split_dir = resolve_devkit_root(devkit_root, hint=hint) / SPLIT_CONFIG_DIR
    return sorted(p.stem for p in split_dir.glob("*.yaml"))


def _scene_filter_name(defaults: Any, path: Path) -> str:
    entries = defaults if isinstance(defaults, list) else [defaults]
    for entry in entries:
        if isinstance(entry, dict) and "scene_filter" in entry:
            name = entry["scene_filter"]
            if not isinstance(name, str) or not name:
                break
            return name
    raise SceneFilterError("split file has no 'defaults: - scene_filter: NAME' entry", path=path)


def resolve_split(name: str, devkit_root: str | Path | None = None, *, hint: str = "") -> tuple[str, SceneFilter]:
    """(data_split, SceneFilter) of NAVSIM split ``name`` (e.g. navtrain -> ("trainval", ...)).
    ``hint`` is passed to :func:`resolve_devkit_root`."""
    root = resolve_devkit_root(devkit_root, hint=hint)
    split_dir = root / SPLIT_CONFIG_DIR
    if not name or "/" in name or "\\" in name or name.startswith("."):
        raise SceneFilterError(f"invalid split name {name!r}", path=split_dir)
    split_path = split_dir / f"{name}.yaml"
    if not split_path.is_file():
        raise SceneFilterError(f"unknown split {name!r}; available: {available_splits(root)}", path=split_dir)
    data = _read_yaml_mapping(split_path)
    data_split = data.get("data_split")
    if not isinstance(data_split, str) or not data_split:
        raise SceneFilterError(f"split file has no data_split string (got {data_split!r})", path=split_path)
    filter_name = _scene_filter_name(data.get("defaults"), split_path)
    filter_path = split_dir / "scene_filter" / f"{filter_name}.yaml"
    if not filter_path.is_file():
        raise SceneFilterError(
            f"split {name!r} names scene filter {filter_name!r}, which does not exist", path=filter_path
        )
    return data_split, load_scene_filter(filter_path)
