"""NAVSIM's conventions as a NAVSIM user relies on them: ``$NAVSIM_EXP_ROOT`` as the parent of caches and runs
(real ``wam-cache build`` / ``wam-train run`` invocations), and validation logs named by a NAVSIM split or a
scene-filter YAML (``data.val_split`` / ``data.val_scene_filter``) for training and for ``eval --subset val``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from click.testing import CliRunner

from _trainer_cache import FAST, FEATURE_DIM, ensure_trainer_cache
from cache.index import read_samples_table
from latentwam.cli import main as train_cli
from latentwam.config import DataConfig, load_experiment
from latentwam.sampling import split_by_log
from latentwam.evaluate import _subset_indices
from pipeline.cli import main as cache_cli
from wamcore.config import ConfigError
from wamcore.paths import default_cache_path, default_run_dir

REPO = Path(__file__).resolve().parents[1]
DEMO_CONFIG = REPO / "configs/demo.yaml"
RUN_NAME = "latentwam-demo"  # configs/demo.yaml's name


def _build(ds, *extra):
    w, h = ds.image_size  # data root and devkit come from $OPENSCENE_DATA_ROOT / $NAVSIM_DEVKIT_ROOT
    args = ["build", "--teacher", "tiny", "--teacher-option", f"feature_dim={FEATURE_DIM}", "--workers", "0",
            "--source-size", f"{w}x{h}", *extra]
    res = CliRunner().invoke(cache_cli, [str(a) for a in args])
    assert res.exit_code == 0, res.output
    return res


def _train(cache, *overrides, out=None):
    args = ["run", "--config", str(DEMO_CONFIG), "--cache", str(cache), "--quiet"]
    if out is not None:
        args += ["--out", str(out)]
    for s in [*FAST, "train.max_steps=1", *overrides]:
        args += ["--set", s]
    res = CliRunner().invoke(train_cli, args)
    assert res.exit_code == 0, res.output
    return res


def _checkpoints(run_dir: Path) -> list[str]:
    return sorted(p.name for p in (run_dir / "checkpoints").iterdir())


@pytest.fixture
def trainer_cache(demo_dataset, tmp_path_factory):
    return ensure_trainer_cache(demo_dataset, tmp_path_factory.getbasetemp())


# ---------------------------------------------------------------------------------------------------
# $NAVSIM_EXP_ROOT


@pytest.mark.slow
def test_navsim_exp_root_is_the_default_parent_of_caches_and_runs(demo_env, tmp_path, monkeypatch):
    exp, work = tmp_path / "exp", tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("NAVSIM_EXP_ROOT", str(exp))
    _build(demo_env, "--split", demo_env.train_split)
    cache = exp / "caches" / f"{demo_env.train_split}_tiny.zarr"
    assert (cache / "manifest.json").is_file()
    _train(cache)
    assert _checkpoints(exp / "runs" / RUN_NAME)
    assert sorted(p.name for p in work.iterdir()) == []  # nothing went to ./caches or ./runs

    # Explicit paths win; the experiment root gets nothing more.
    _build(demo_env, "--split", demo_env.test_split, "--out", tmp_path / "mine" / "test.zarr")
    assert (tmp_path / "mine" / "test.zarr" / "manifest.json").is_file()
    _train(cache, out=tmp_path / "mine" / "run")
    assert _checkpoints(tmp_path / "mine" / "run")
    assert sorted(p.name for p in (exp / "caches").iterdir()) == [cache.name]
    assert sorted(p.name for p in (exp / "runs").iterdir()) == [RUN_NAME]
    assert sorted(p.name for p in work.iterdir()) == []


@pytest.mark.slow
def test_without_navsim_exp_root_outputs_go_below_the_working_directory(demo_env, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("NAVSIM_EXP_ROOT", raising=False)
    _build(demo_env, "--split", demo_env.test_split)
    assert (tmp_path / "caches" / f"{demo_env.test_split}_tiny.zarr" / "manifest.json").is_file()
    assert default_run_dir("x") == str(Path("runs") / "x")
    assert default_cache_path("vggt", split_file="/a/b/my_filter.yaml") == str(Path("caches") / "my_filter_vggt.zarr")
    monkeypatch.setenv("NAVSIM_EXP_ROOT", "")  # set but empty counts as unset
    assert default_cache_path("tiny", split="navtrain") == str(Path("caches") / "navtrain_tiny.zarr")
    monkeypatch.setenv("NAVSIM_EXP_ROOT", "~/exp")
    assert default_run_dir("x") == str(Path.home() / "exp" / "runs" / "x")


# ---------------------------------------------------------------------------------------------------
# data.val_split / data.val_scene_filter


def _samples(path):
    table = read_samples_table(path)
    return table.log, table.token


def _logs_of(logs, indices) -> set[str]:
    return {logs[i] for i in indices}


def test_val_split_and_val_scene_filter_hold_out_exactly_the_logs_the_yaml_names(demo_env, trainer_cache):
    path, train_logs, test_logs = trainer_cache
    logs, tokens = _samples(path)
    filter_yaml = demo_env.split_dir / "scene_filter" / f"{demo_env.test_split}.yaml"
    named = set(yaml.safe_load(filter_yaml.read_text())["log_names"])
    assert named == set(test_logs)

    by_name = load_experiment(DEMO_CONFIG, [f"data.val_split={demo_env.test_split}"]).data
    train, val = split_by_log(logs, by_name, tokens=tokens)
    assert _logs_of(logs, val) == named and _logs_of(logs, train) == set(train_logs)
    assert sorted([*train, *val]) == list(range(len(logs)))

    by_path = load_experiment(DEMO_CONFIG, [f"data.val_scene_filter={filter_yaml}"]).data
    train2, val2 = split_by_log(logs, by_path, tokens=tokens)
    assert list(train2) == list(train) and list(val2) == list(val)

    # The build's other split, named by path: its logs are the held-out ones now.
    other = demo_env.split_dir / "scene_filter" / f"{demo_env.train_split}.yaml"
    _, val3 = split_by_log(logs, DataConfig(val_scene_filter=str(other)), tokens=tokens)
    assert _logs_of(logs, val3) == set(train_logs)


def _write_filter(path: Path, *, log_names=None, tokens=None) -> Path:
    path.write_text(yaml.safe_dump({
        "_target_": "navsim.common.dataclasses.SceneFilter", "_convert_": "all", "num_history_frames": 4,
        "num_future_frames": 10, "frame_interval": None, "has_route": True, "max_scenes": None,
        "log_names": log_names, "tokens": tokens}))
    return path


def test_token_filters_validate_on_the_listed_scenes_and_keep_their_logs_out_of_training(trainer_cache, tmp_path):
    path, train_logs, test_logs = trainer_cache
    logs, tokens = _samples(path)
    of_log = {log: [i for i, name in enumerate(logs) if name == log] for log in set(logs)}
    picked = of_log[train_logs[0]][1:4]
    # Tokens only: validation is exactly those samples; no sample of their log is trained on.
    only_tokens = _write_filter(tmp_path / "tokens.yaml", tokens=[tokens[i] for i in picked])
    train, val = split_by_log(logs, DataConfig(val_scene_filter=str(only_tokens)), tokens=tokens)
    assert list(val) == picked
    assert sorted(train) == sorted(i for i in range(len(logs)) if logs[i] != train_logs[0])
    # Logs and tokens (as NAVSIM applies both): the listed logs are held out, the listed tokens of them validated.
    test_idx = of_log[test_logs[0]]
    both = _write_filter(tmp_path / "both.yaml", log_names=[test_logs[0]],
                         tokens=[tokens[test_idx[0]], tokens[test_idx[2]], tokens[picked[0]]])
    train, val = split_by_log(logs, DataConfig(val_scene_filter=str(both)), tokens=tokens)
    assert list(val) == [test_idx[0], test_idx[2]]
    assert sorted(train) == sorted(i for i in range(len(logs)) if logs[i] != test_logs[0])
    experiment = load_experiment(DEMO_CONFIG, [f"data.val_scene_filter={both}"])
    indices, _ = _subset_indices(str(path), "val", experiment)  # wam-train eval --subset val
    assert list(indices) == [test_idx[0], test_idx[2]]


def test_at_most_one_validation_choice(demo_env):
    with pytest.raises(ConfigError, match=r"data\.val_logs and data\.val_split are set together.*at most one"):
        load_experiment(DEMO_CONFIG, ['data.val_logs=["x"]', "data.val_split=demo_test"])
    with pytest.raises(ConfigError, match=r"data\.val_scene_filter and data\.val_fraction"):
        DataConfig(val_scene_filter="f.yaml", val_fraction=0.2)
    with pytest.raises(ConfigError, match=r"data\.val_split"):
        DataConfig(val_split="")


def test_val_filter_errors_name_the_field_the_file_and_the_problem(demo_env, trainer_cache, tmp_path, monkeypatch):
    path, _, _ = trainer_cache
    logs, tokens = _samples(path)

    def split(**kw):
        return split_by_log(logs, DataConfig(**kw), tokens=tokens)

    with pytest.raises(ConfigError, match=r"data\.val_split: .*unknown split 'navval'; available: "
                                          r"\['demo_test', 'demo_train'\]"):
        split(val_split="navval")
    missing = tmp_path / "gone.yaml"
    with pytest.raises(ConfigError, match=rf"data\.val_scene_filter: {missing}: split file not found"):
        split(val_scene_filter=str(missing))
    empty = _write_filter(tmp_path / "empty.yaml")
    with pytest.raises(ConfigError, match=rf"{empty}: the scene filter lists no log_names and no tokens"):
        split(val_scene_filter=str(empty))
    elsewhere = _write_filter(tmp_path / "elsewhere.yaml", log_names=["log_not_cached"])
    with pytest.raises(ConfigError, match=rf"{elsewhere}: none of its 1 log_names is in the cache"):
        split(val_scene_filter=str(elsewhere))
    bad = tmp_path / "bad.yaml"
    bad.write_text("log_names: one_log\n")
    with pytest.raises(ConfigError, match=rf"{bad}: log_names must be a list"):
        split(val_scene_filter=str(bad))
    monkeypatch.delenv("NAVSIM_DEVKIT_ROOT")
    with pytest.raises(ConfigError, match=r"NAVSIM_DEVKIT_ROOT.*data\.val_scene_filter"):
        split(val_split="demo_test")


@pytest.mark.slow
def test_training_and_eval_hold_out_the_val_split(demo_env, trainer_cache, tmp_path):
    path, _, test_logs = trainer_cache
    logs, _ = _samples(path)
    out = tmp_path / "run"
    _train(path, f"data.val_split={demo_env.test_split}", "train.max_steps=2", "train.trace_samples=true", out=out)
    start = next(r for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
                 if r.get("event") == "start")
    n_test = sum(log in test_logs for log in logs)
    assert (start["train_samples"], start["val_samples"]) == (len(logs) - n_test, n_test)
    seen = [int(i) for line in (out / "trace" / "rank_0.txt").read_text().splitlines() for i in line.split()[1:]]
    assert seen and not _logs_of(logs, seen) & set(test_logs)
    res = CliRunner().invoke(train_cli, ["eval", "--checkpoint", str(out), "--cache", str(path), "--subset", "val",
                                         "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["num_samples"] == n_test
