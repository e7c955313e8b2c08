"""`wam-cache build --teacher none`: a cache without teacher features, for evaluation and prediction.

The demo world's test split is built twice through the real `wam-cache` CLI, with the tiny teacher and with
`--teacher none`; one small checkpoint (two steps on the shared trainer cache) is evaluated, run for
prediction and drawn on both through the real `wam-train` CLI. Planning never reads teacher features, so every number
and every trajectory must be the same; what needs the features (reading them, training with geometry
distillation) is refused with one line, and so is resuming one kind of store as the other.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

from _trainer_cache import FAST, FEATURE_DIM
from cache.errors import CacheNoFeaturesError
from cache.reader import CacheReader
from latentwam.cli import main as train_cli
from pipeline.cli import main as cache_cli

REPO = Path(__file__).resolve().parents[1]
DEMO = str(REPO / "configs/demo.yaml")


def _sets(*settings: str) -> list[str]:
    return [a for s in settings for a in ("--set", s)]


def _train(*args):
    return CliRunner().invoke(train_cli, list(map(str, args)), prog_name="wam-train")


def _cache(*args):
    return CliRunner().invoke(cache_cli, list(map(str, args)), prog_name="wam-cache")


def _one_error_line(result, prog: str, *, after_progress: bool = False) -> str:
    """The one error line of a refused command; ``after_progress``: a build refused after planning, whose
    stderr has its progress lines before the error."""
    assert result.exit_code == 2, (result.exit_code, result.stderr, result.exception)
    lines = result.stderr.strip().splitlines()
    errors = [line for line in lines if line.startswith(f"{prog}: error: ")]
    assert errors == lines[-1:] and (after_progress or len(lines) == 1), result.stderr
    return lines[-1]


def _build(demo_dataset, out: Path, *teacher_args: str):
    """`wam-cache build` of the demo test split (the held-out log the trainer's eval tests use)."""
    w, h = demo_dataset.image_size
    return _cache("build", "--split", demo_dataset.test_split, "--data-root", demo_dataset.root, "--devkit-root",
                  demo_dataset.devkit_root, "--out", out, *teacher_args, "--workers", "0", "--source-size",
                  f"{w}x{h}", "--device", "cpu")


TINY = ("--teacher", "tiny", "--teacher-option", f"feature_dim={FEATURE_DIM}")


@pytest.fixture(scope="module")
def caches(demo_dataset, tmp_path_factory) -> tuple[Path, Path]:
    """(the test split with the tiny teacher, the same split with --teacher none)."""
    base = tmp_path_factory.mktemp("teacherless")
    full, none = base / "test_tiny.zarr", base / "test_none.zarr"
    for out, args in ((full, TINY), (none, ("--teacher", "none"))):
        r = _build(demo_dataset, out, *args)
        assert r.exit_code == 0, r.stderr
    return full, none


@pytest.mark.slow
def test_eval_predict_and_visualize_give_exactly_what_the_cache_with_a_teacher_gives(caches, trained_run, tmp_path):
    full, none = caches
    reports = {}
    for c in (full, none):
        r = _train("eval", "--checkpoint", trained_run, "--cache", c, "--json")  # vision check and ego MLP on
        assert r.exit_code == 0, r.stderr
        reports[c] = json.loads(r.stdout)
        assert reports[c].pop("cache") == str(c)
    a, b = reports[full], reports[none]
    assert a["num_samples"] > 0 and a["ego_mlp"] and a["images_shuffled"] and a["model"]["ego_status"]
    # Every number to the last bit (repr round-trips a float; NaN compares as its text).
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)

    def written(command: str, suffix: str) -> list[bytes]:
        """The file ``command`` writes from each cache."""
        files = []
        for c in (full, none):
            out = tmp_path / f"{c.stem}{suffix}"
            r = _train(command, "--checkpoint", trained_run, "--cache", c, "--out", out, "--device", "cpu")
            assert r.exit_code == 0, r.stderr
            files.append(out.read_bytes())
        return files

    pickles = written("predict", ".pkl")
    # Same tokens in the same order with bit-identical poses: the same bytes.
    assert pickles[0] == pickles[1] and CacheReader(none, features=False).tokens[0].encode() in pickles[1]
    pictures = written("visualize", ".png")
    assert pictures[0] == pictures[1]


def test_inspect_and_verify_say_what_it_is_and_it_has_no_features_array(caches):
    full, none = caches
    assert not (none / "features").exists() and (full / "features").is_dir()
    assert "features" not in zarr.open_group(str(none), mode="r")
    # Validity means "usable for planning": the same frames as with a teacher (every camera decoded).
    valid = [np.asarray(zarr.open_group(str(c), mode="r")["frame_valid"][...]) for c in (full, none)]
    assert valid[0].all() and np.array_equal(valid[0], valid[1])

    r = _cache("inspect", none)
    assert r.exit_code == 0, r.stderr
    assert "  features: none (built with --teacher none)" in r.stdout and "teacher: none" in r.stdout, r.stdout
    d = json.loads(_cache("inspect", none, "--json").stdout)
    f = json.loads(_cache("inspect", full, "--json").stdout)
    assert d["features"] is False and f["features"] is True and "features" not in d["arrays"]
    assert (d["num_patches"], d["feature_dim"], d["teacher"]["name"]) == (0, 0, "none")
    assert d["frames_by_reason"] == f["frames_by_reason"] == {"ok": d["num_frames"]}
    assert d["supervision_coverage"]["align"] == 0.0 and d["supervision_coverage"]["traj"] == 1.0

    r = _cache("verify", none)
    assert r.exit_code == 0, r.stdout
    assert ": OK" in r.stdout and "features: none (built with --teacher none)" in r.stdout, r.stdout
    v = json.loads(_cache("verify", none, "--json").stdout)
    assert v["ok"] and v["features"] == "none" and v["frames_checked"] == d["num_frames"]
    assert v["shards_checked"] == v["shards_total"] == d["shards_total"]


def test_reading_features_from_it_is_a_typed_error_and_the_rest_reads_as_with_a_teacher(caches):
    full, none = caches
    with pytest.raises(CacheNoFeaturesError, match="built with --teacher none") as err:
        CacheReader(none).get_batch([0])
    assert str(none) in str(err.value)
    n = len(CacheReader(none, features=False))
    got = CacheReader(none, features=False).get_batch(np.arange(n))
    want = CacheReader(full, features=False).get_batch(np.arange(n))
    assert "features" not in got and got.keys() == want.keys()
    for key in want:
        assert np.array_equal(got[key], want[key]), key


@pytest.mark.slow
def test_training_with_geometry_distillation_is_refused_and_without_it_trains(caches, tmp_path):
    _, none = caches
    out = tmp_path / "run"
    line = _one_error_line(_train("run", "--config", DEMO, "--cache", none, "--out", out, "--quiet",
                                  *_sets(*FAST)), "wam-train")
    assert str(none) in line and "built with --teacher none" in line and "loss.align_weight=0.1" in line, line
    assert "set model.geometry.mode=off" in line and "build the cache with a teacher" in line, line
    assert not (out / "checkpoints").exists() or not any((out / "checkpoints").iterdir())

    r = _train("run", "--config", DEMO, "--cache", none, "--out", tmp_path / "off", "--quiet",
               *_sets(*FAST, "model.geometry.mode=off", "train.max_steps=1"))
    assert r.exit_code == 0, r.stderr
    assert "finished: 1/1 steps" in r.stderr, r.stderr


def test_teacher_weights_or_options_with_teacher_none_are_one_error_line(demo_dataset, tmp_path):
    for flag, value in (("--teacher-weights", tmp_path / "w.safetensors"), ("--teacher-option", "feature_dim=64")):
        out = tmp_path / "x.zarr"
        line = _one_error_line(_build(demo_dataset, out, "--teacher", "none", flag, value), "wam-cache")
        assert f"--teacher none loads no teacher, so {flag} has nothing to apply to" in line, line
        assert not out.exists()


def test_resuming_one_kind_of_store_as_the_other_is_refused_naming_the_field(caches, demo_dataset, tmp_path):
    full, none = caches
    for src, args, stored, asked in ((none, TINY, False, True), (full, ("--teacher", "none"), True, False)):
        store = tmp_path / src.name
        shutil.copytree(src, store)
        line = _one_error_line(_build(demo_dataset, store, *args), "wam-cache", after_progress=True)
        assert "a cache built from a different plan already exists here" in line, line
        assert f"layout.features (stored {stored}, this build {asked})" in line, line
        assert (store / "manifest.json").exists() and (store / "features").exists() == (src == full)
