"""The public Latent-WAM release's files <-> our checkpoints (latentwam.released_checkpoint, `wam-train
import-released` / `export-released`).

A tiny released-variant model (12-block 64-wide encoder, 64-wide decoders, 4 scene queries, teacher features 64)
has exactly the release's key set with smaller shapes; the full-size layout (444 keys, their shapes) is checked
on the meta device against the list below, written from the release's published model.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file, save_file

from latentwam.checkpoint import FORMAT_VERSION, load_checkpoint, load_trained_model, save_checkpoint
from latentwam.cli import main as cli
from latentwam.config import load_experiment, to_dict
from latentwam.model import build_model
from latentwam.released_checkpoint import (
    RELEASE_CONFIG,
    ReleaseConfigError,
    ReleaseError,
    config_from_release_json,
    export_released,
    import_released,
    release_config_json,
    release_state_dict,
)
from test_model import make_batch

ROOT = Path(__file__).resolve().parents[1]
RELEASED = ROOT / "configs" / "released.yaml"
# What config.json cannot say (the encoder's width and heads; its depth stays the release's 12, so that the key
# set is the release's): given again on import with --set.
REPO = Path(__file__).resolve().parents[1]
ENCODER_SET = ["model.encoder.embed_dim=64", "model.encoder.num_heads=2"]
# The rest of the tiny model, in fields config.json records (transformer, geometry, scene tokens).
TINY_SET = [*ENCODER_SET, "model.latent_dim=64", "model.world_model.num_heads=2", "model.trajectory.num_heads=2",
            "model.world_model.ffn_dim=128", "model.trajectory.ffn_dim=128", "model.geometry.teacher_feature_dim=64",
            "model.encoder.num_scene_queries=4"]
WM = "temporal_world_model.future_decoder.layers."


# ---- the release's full-size layout (its model.safetensors: 444 float32 tensors) ---------------------------------


def release_layout() -> dict[str, tuple[int, ...]]:
    """The release's 444 keys and shapes: DINOv2-B in Hugging Face names, latent 256, ffn 1024, 4 + 4 decoder
    layers (the world model's stored four times), 4 frames x 3 views x 16 scene tokens, teacher features 2048."""
    e, d, f, h = 768, 256, 1024, 1024  # encoder width, latent, decoder ffn, the release's MLP hidden width
    out: dict[str, tuple[int, ...]] = {
        "vision_encoder.embeddings.cls_token": (1, 1, e), "vision_encoder.embeddings.mask_token": (1, e),
        "vision_encoder.embeddings.position_embeddings": (1, 37 * 37 + 1, e),
        "vision_encoder.embeddings.patch_embeddings.projection.weight": (e, 3, 14, 14),
        "vision_encoder.embeddings.patch_embeddings.projection.bias": (e,),
    }
    for n in range(12):
        p = f"vision_encoder.encoder.layer.{n}."
        for name in ("attention.attention.query", "attention.attention.key", "attention.attention.value",
                     "attention.output.dense"):
            out.update({f"{p}{name}.weight": (e, e), f"{p}{name}.bias": (e,)})
        out.update({f"{p}norm1.weight": (e,), f"{p}norm1.bias": (e,), f"{p}norm2.weight": (e,), f"{p}norm2.bias": (e,),
                    f"{p}layer_scale1.lambda1": (e,), f"{p}layer_scale2.lambda1": (e,),
                    f"{p}mlp.fc1.weight": (4 * e, e), f"{p}mlp.fc1.bias": (4 * e,),
                    f"{p}mlp.fc2.weight": (e, 4 * e), f"{p}mlp.fc2.bias": (e,)})
    out.update({"vision_encoder.layernorm.weight": (e,), "vision_encoder.layernorm.bias": (e,),
                "scene_embeds": (1, 4, 3, 16, e),
                "dino_projector.0.weight": (h, e), "dino_projector.0.bias": (h,), "dino_projector.1.weight": (h,),
                "dino_projector.1.bias": (h,), "dino_projector.4.weight": (d, h), "dino_projector.4.bias": (d,),
                "dino_projector.5.weight": (d,), "dino_projector.5.bias": (d,),
                "geometry_projector.0.weight": (h, d), "geometry_projector.0.bias": (h,),
                "geometry_projector.1.weight": (h,), "geometry_projector.1.bias": (h,),
                "geometry_projector.3.weight": (2048, h), "geometry_projector.3.bias": (2048,),
                "status_encoder.weight": (d, 8), "status_encoder.bias": (d,), "waypoint_mode_ref.weight": (32, d),
                "mode_encoder.0.weight": (h, d), "mode_encoder.0.bias": (h,), "mode_encoder.2.weight": (d, h),
                "mode_encoder.2.bias": (d,), "keyval_embedding.weight": (49, d), "trajectory_queries.weight": (32, d),
                "world_queries.weight": (147, d)})
    for i in range(4):
        p = f"trajectory_decoder.layers.{i}."
        for attn in ("self_attn", "multihead_attn"):
            out.update({f"{p}{attn}.in_proj_weight": (3 * d, d), f"{p}{attn}.in_proj_bias": (3 * d,),
                        f"{p}{attn}.out_proj.weight": (d, d), f"{p}{attn}.out_proj.bias": (d,)})
        out.update(_ffn_and_norms(p, d, f))
    for head, n_out in (("_mlp", 3), ("_cls_mlp", 1)):
        out.update({f"trajectory_head.{head}.0.weight": (h, d), f"trajectory_head.{head}.0.bias": (h,),
                    f"trajectory_head.{head}.2.weight": (n_out, h), f"trajectory_head.{head}.2.bias": (n_out,)})
    for j in range(4):
        p = f"{WM}{j}."
        for attn in ("self_attn", "cross_attn"):
            for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
                out.update({f"{p}{attn}.{proj}.weight": (d, d), f"{p}{attn}.{proj}.bias": (d,)})
        out.update(_ffn_and_norms(p, d, f))
    for name, n_out in (("cmd", 4), ("velocity", 2), ("acceleration", 2)):
        p = f"ego_status_decoder.{name}_decoder."
        out.update({f"{p}0.weight": (h, d), f"{p}0.bias": (h,), f"{p}2.weight": (n_out, h), f"{p}2.bias": (n_out,)})
    return out


def _ffn_and_norms(p: str, d: int, f: int) -> dict[str, tuple[int, ...]]:
    return {f"{p}linear1.weight": (f, d), f"{p}linear1.bias": (f,), f"{p}linear2.weight": (d, f),
            f"{p}linear2.bias": (d,), **{f"{p}norm{k}.{w}": (d,) for k in (1, 2, 3) for w in ("weight", "bias")}}


@pytest.mark.slow
def test_full_size_layout_is_the_releases_444_keys_and_shapes():
    expected = release_layout()
    assert len(expected) == 444
    assert sum(math.prod(s) for s in expected.values()) == 100_494_860  # the release's values, 4 world-model copies
    model = build_model(load_experiment(RELEASED).model, device="meta")
    got = release_state_dict(model)
    assert {k: tuple(v.shape) for k, v in got.items()} == expected
    assert {v.dtype for v in got.values()} == {torch.float32}
    assert not any(k.startswith("target_vision_encoder.") for k in got)  # the EMA copy is not published


def _model_summary(*args: str) -> str:
    out = subprocess.run([sys.executable, "-c", "from latentwam.cli import main; main(prog_name='wam-train')",
                          "model-summary", "--config", str(RELEASED), *args], capture_output=True, text=True,
                         timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.slow
def test_model_summary_of_configs_released_counts_the_releases_parameters():
    summary = json.loads(_model_summary("--json"))  # the installed command, in its own process
    text = CliRunner().invoke(cli, ["model-summary", "--config", str(RELEASED)], prog_name="wam-train")
    assert text.exit_code == 0 and "100,494,860" in text.output, text.output  # the text report
    # The release's 100,494,860 values count the world model's one shared layer (1,053,440 values) four times,
    # as its file stores it; counted once per tensor: 100,494,860 - 3 x 1,053,440. The EMA copy of the encoder
    # (86,580,480, not in the file) is in neither.
    assert summary["release_file_total"] == 100_494_860, summary
    assert summary["online_total"] == 100_494_860 - 3 * 1_053_440 == 97_334_540, summary
    assert summary["ema_target"] == summary["vision_encoder"] == 86_580_480, summary


def test_released_yaml_is_the_releases_default_config_json():
    assert to_dict(config_from_release_json(RELEASE_CONFIG)) == to_dict(load_experiment(RELEASED))
    assert release_config_json(load_experiment(RELEASED)) == RELEASE_CONFIG
    assert list(release_config_json(load_experiment(RELEASED))) == list(RELEASE_CONFIG)


# ---- a tiny released model: export, import, export ---------------------------------------------------------------


def _tiny_model(seed: int = 0):
    experiment = load_experiment(RELEASED, TINY_SET)
    torch.manual_seed(seed)
    model = build_model(experiment.model, load_weights=False)
    with torch.no_grad():  # non-trivial values everywhere (layer scales, norms and tokens start constant)
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        model.target_vision_encoder.load_state_dict(model.vision_encoder.state_dict())  # as an import sets it
    return model.eval(), experiment


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(model, experiment, its checkpoint file, the exported model.safetensors, config.json)."""
    base = tmp_path_factory.mktemp("released")
    model, experiment = _tiny_model()
    ckpt = save_checkpoint(base / "orig" / "checkpoints" / "step-00000000.pt", {
        "format_version": FORMAT_VERSION, "step": 0, "model": model.state_dict(), "config": to_dict(experiment)})
    weights, config = export_released(ckpt, base / "a" / "model.safetensors")
    return model, experiment, ckpt, weights, config


def _import(weights, out, *extra, config=None):
    args = ["import-released", str(weights), "--out", str(out), *(f"--set={s}" for s in ENCODER_SET), *map(str, extra)]
    if config is not None:
        args += ["--config", str(config)]
    return CliRunner().invoke(cli, args, prog_name="wam-train")


def _one_error_line(r) -> str:
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("wam-train: error: "), r.stderr
    return lines[0]


def test_export_import_export_is_byte_identical(tiny, tmp_path):
    _, _, _, weights, config = tiny
    assert config.read_text().endswith("}\n") and list(json.loads(config.read_text())) == list(RELEASE_CONFIG)
    r = _import(weights, tmp_path / "run", config=config)
    assert r.exit_code == 0, r.output
    again, config_again = export_released(tmp_path / "run", tmp_path / "b" / "model.safetensors")
    assert again.read_bytes() == weights.read_bytes()
    assert config_again.read_bytes() == config.read_bytes()
    # safetensors without metadata, as the release writes it; the key set is the release's (small shapes).
    header = json.loads(weights.read_bytes()[8:8 + int.from_bytes(weights.read_bytes()[:8], "little")])
    assert "__metadata__" not in header and set(header) == set(release_layout())
    assert {v["dtype"] for v in header.values()} == {"F32"}


@pytest.mark.slow
def test_outputs_are_bit_identical_after_export_and_import(tiny, tmp_path):
    model, experiment, _, weights, config = tiny
    done = import_released(weights, config, tmp_path / "run", overrides=ENCODER_SET)
    loaded, loaded_experiment, info = load_trained_model(done.checkpoint)
    assert to_dict(loaded_experiment) == to_dict(experiment) and info["step"] == 0 and "optimizer" not in info
    batch = make_batch(experiment.model, b=2, seed=1)
    with torch.no_grad():
        for name in ("forward", "plan"):
            a, b = getattr(model, name)(batch), getattr(loaded, name)(batch)
            assert set(a) == set(b) and a, name
            for key in a:
                if isinstance(a[key], torch.Tensor):
                    assert torch.equal(a[key], b[key]), (name, key)
    for k, v in model.state_dict().items():  # the target encoder included (set equal to the vision encoder)
        assert torch.equal(v, loaded.state_dict()[k]), k


def test_imported_checkpoint_records_the_source(tiny, tmp_path):
    _, _, _, weights, config = tiny
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()
    r = _import(weights, tmp_path / "run", "--sha256", digest.upper(), config=config)
    assert r.exit_code == 0, r.output
    state = load_checkpoint(tmp_path / "run")
    assert Path(state["path"]).name == "step-00000000.pt" and state["step"] == 0
    assert state["source"]["kind"] == "latent-wam release" and state["source"]["sha256"] == digest
    assert state["source"]["path"] == str(weights.resolve())
    assert state["source"]["config_json"] == json.loads(config.read_text())
    assert state["config"]["model"]["variant"] == "released" and "optimizer" not in state
    assert state["code_version"].keys() >= {"package", "git_commit"}
    # A run directory that holds a checkpoint is never overwritten.
    line = _one_error_line(_import(weights, tmp_path / "run", config=config))
    assert "already holds checkpoints" in line and str(tmp_path / "run") in line


@pytest.mark.slow
def test_resuming_an_imported_run_says_in_one_line_that_it_holds_weights_only(imported_run, trainer_cache):
    """An imported run has no optimiser, schedule or data-order state: `wam-train run --resume` on it is one
    line naming the checkpoint and what it lacks, not a KeyError."""
    r = CliRunner().invoke(cli, ["run", "--config", str(REPO / "configs/released.yaml"), "--cache",
                                       str(trainer_cache[0]), "--out", str(imported_run), "--resume",
                                       *[a for s in ENCODER_SET for a in ("--set", s)]], prog_name="wam-train")
    line = _one_error_line(r)
    assert "step-00000000.pt holds weights only" in line and "latent-wam release" in line and "no optimiser" in line


def test_sha256_mismatch_is_refused_before_the_file_is_read(tiny, tmp_path):
    _, _, _, weights, config = tiny
    actual = hashlib.sha256(weights.read_bytes()).hexdigest()
    line = _one_error_line(_import(weights, tmp_path / "run", "--sha256", "0" * 64, config=config))
    assert str(weights) in line and "0" * 64 in line and actual in line
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    line = _one_error_line(_import(junk, tmp_path / "run", "--sha256", "1" * 64, config=config))
    assert "SHA-256" in line and hashlib.sha256(b"not a safetensors file").hexdigest() in line
    assert "not a readable safetensors" in _one_error_line(_import(junk, tmp_path / "run", config=config))
    assert not (tmp_path / "run").exists()


def _edited(weights: Path, tmp_path: Path, edit) -> Path:
    tensors = load_file(str(weights))
    edit(tensors)
    out = tmp_path / "edited.safetensors"
    save_file(tensors, str(out))
    return out


Q0 = "vision_encoder.encoder.layer.0.attention.attention.query.weight"
K1 = f"{WM}2.cross_attn.k_proj.weight"


@pytest.mark.parametrize("edit, named", [
    (lambda t: t.update({"vision_encoder.encoder.layer.0.attention.attention.q.weight": t.pop(Q0)}),
     ["1 missing: " + Q0, "1 unexpected: vision_encoder.encoder.layer.0.attention.attention.q.weight"]),
    (lambda t: t.pop("trajectory_head._cls_mlp.2.bias"), ["1 missing: trajectory_head._cls_mlp.2.bias"]),
    (lambda t: t.update({"geometry_decoder.weight": torch.zeros(2)}), ["1 unexpected: geometry_decoder.weight"]),
    (lambda t: t.update({"keyval_embedding.weight": torch.zeros(12, 64)}),
     ["keyval_embedding.weight expected [13, 64] got [12, 64]"]),
    (lambda t: t.update({K1: t[K1] + 1e-3}), [f"{K1}: differs from {WM}0.cross_attn.k_proj.weight"]),
    (lambda t: t.update({"world_queries.weight": t["world_queries.weight"].half()}),
     ["world_queries.weight: dtype torch.float16"]),
], ids=["renamed", "missing", "extra", "mis-shaped", "copies-differ", "dtype"])
def test_a_file_that_does_not_fit_is_refused_naming_the_key(tiny, tmp_path, edit, named):
    _, _, _, weights, config = tiny
    line = _one_error_line(_import(_edited(weights, tmp_path, edit), tmp_path / "run", config=config))
    assert all(n in line for n in named), line
    assert not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.parametrize("field, value, named", [
    ("data.time_offsets_s", [-1.0, 0.0, 2.0, 4.0], "data.time_offsets_s"),
    ("data.num_views", 4, "data.num_views"),
    ("vision.feature_dim", 384, "vision.feature_dim is 384, which this experiment cannot represent"),
    ("vision.model_id", "facebook/dinov2-giant", "vision.model_id"),
    ("training.temporal_attention_mask", "block_causal", "training.temporal_attention_mask is not a field"),
], ids=["offsets", "views", "feature-dim", "model-id", "unknown-field"])
def test_a_config_json_value_we_cannot_represent_is_refused_naming_the_field(tiny, tmp_path, field, value, named):
    _, _, _, weights, config = tiny
    data = json.loads(config.read_text())
    section, name = field.split(".")
    data[section][name] = value
    edited = tmp_path / "config.json"
    edited.write_text(json.dumps(data))
    line = _one_error_line(_import(weights, tmp_path / "run", config=edited))
    assert named in line and str(edited) in line, line
    with pytest.raises(ReleaseConfigError) as info:
        config_from_release_json(data, overrides=ENCODER_SET)
    assert info.value.field == field


def test_export_refuses_a_paper_checkpoint_in_one_line(tmp_path):
    experiment = load_experiment(ROOT / "configs" / "demo.yaml")
    model = build_model(experiment.model, load_weights=False)
    save_checkpoint(tmp_path / "paper" / "checkpoints" / "step-00000001.pt", {
        "format_version": FORMAT_VERSION, "step": 1, "model": model.state_dict(), "config": to_dict(experiment)})
    r = CliRunner().invoke(cli, ["export-released", str(tmp_path / "paper"), "--out", str(tmp_path / "m.safetensors")],
                           prog_name="wam-train")
    assert "model.variant is 'paper'" in _one_error_line(r)
    assert not list(tmp_path.glob("*.safetensors")) and not (tmp_path / "config.json").exists()
    with pytest.raises(ReleaseError):
        release_state_dict(model)


# ---- every command loads an imported checkpoint -----------------------------------------------------------------


@pytest.fixture(scope="module")
def imported_run(tiny, trainer_cache, tmp_path_factory):
    """The tiny release imported with the trainer cache's camera order and preprocessing as its inputs record
    (the default record is the release's NAVSIM 1920x1080 preprocessing, which the synthetic world's 480x270
    images do not have)."""
    from cache.reader import CacheReader
    from latentwam.cache_fit import input_record

    _, _, _, weights, config = tiny
    reader = CacheReader(str(trainer_cache[0]), images=False, features=False)
    out = tmp_path_factory.mktemp("imported") / "run"
    import_released(weights, config, out, overrides=ENCODER_SET, trained_on=input_record(reader.layout, reader.attrs))
    return out


@pytest.mark.slow
def test_eval_and_predict_run_from_an_imported_checkpoint(imported_run, trainer_cache):
    from latentwam.evaluate import evaluate, predict

    path = str(trainer_cache[0])
    # The plan path only (tests/test_released_train.py runs eval's ego-status path on a released checkpoint).
    r = evaluate(str(imported_run), path, batch_size=4, vision_check=False, fit_ego_baseline=False, ego_status=False)
    assert r["model"]["num_samples"] > 0 and math.isfinite(r["model"]["l2_4s"]), r["model"]
    plans = predict(str(imported_run), path, batch_size=4)
    assert plans and all(p.shape == (8, 3) and np.isfinite(p).all() for p in plans.values())


@pytest.mark.slow
def test_the_navsim_agent_plans_from_an_imported_checkpoint(imported_run, trainer_cache, demo_dataset):
    from cache.index import read_samples_table
    from navsim_agent.agent import LatentWAMAgent
    from navsim_agent.agent_input import agent_input_from_log

    agent = LatentWAMAgent(str(imported_run), device="cpu")
    table = read_samples_table(trainer_cache[0])
    token, log = table.token[0], table.log[0]
    ai = agent_input_from_log(demo_dataset.logs_dir / f"{log}.pkl", demo_dataset.sensor_root, token,
                              sensor_config=agent.get_sensor_config())
    poses = agent.compute_trajectory(ai).poses
    assert poses.shape == (8, 3) and np.isfinite(poses).all()


def test_the_default_inputs_record_is_the_releases_navsim_preprocessing(tiny, trainer_cache, tmp_path):
    from latentwam.evaluate import predict

    _, _, _, weights, config = tiny
    done = import_released(weights, config, tmp_path / "run", overrides=ENCODER_SET)
    recorded = load_checkpoint(done.checkpoint)["trained_on"]
    assert recorded["cameras"] == ["CAM_L0", "CAM_F0", "CAM_R0"]
    pp = recorded["preprocess"]
    assert (pp["source_size_wh"], pp["resize_size_wh"], pp["crop_size_wh"]) == ([1920, 1080], [455, 256], [448, 224])
    assert pp["interpolation"] == "pil_bicubic"  # the release's processor resizes raw frames with Pillow's bicubic
    with pytest.raises(ValueError, match="preprocessing of the training cache"):  # 480x270 synthetic images
        predict(str(tmp_path / "run"), str(trainer_cache[0]))


@pytest.mark.slow
def test_the_files_vision_encoder_is_a_transformers_dinov2_with_our_outputs(tiny, tmp_path):
    """The encoder part of the exported file, loaded by transformers' own Dinov2Model (hub names, q / k / v
    apart), computes what our backbone computes: the names and the q / k / v split mean the same there."""
    transformers = pytest.importorskip("transformers")
    model, _, _, weights, _ = tiny
    hf_dir = tmp_path / "dinov2"
    hf_dir.mkdir()
    tensors = {k.removeprefix("vision_encoder."): v for k, v in load_file(str(weights)).items()
               if k.startswith("vision_encoder.")}
    save_file(tensors, str(hf_dir / "model.safetensors"), metadata={"format": "pt"})
    transformers.Dinov2Config(hidden_size=64, num_hidden_layers=12, num_attention_heads=2, intermediate_size=256,
                              patch_size=14, image_size=518).save_pretrained(hf_dir)
    hf, info = transformers.Dinov2Model.from_pretrained(hf_dir, output_loading_info=True)
    assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), info
    x = torch.randn(2, 3, 224, 448, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = hf.eval()(pixel_values=x).last_hidden_state  # (2, 1 + 512, 64)
        got = model.vision_encoder.forward_tokens(x)
    assert got.shape == ref.shape and (got - ref).abs().max().item() < 1e-4


@pytest.mark.slow
def test_a_new_run_starts_from_an_imported_checkpoints_weights(imported_run, trainer_cache, trained_run, tmp_path):
    """``train.init_from``: fine-tuning the release's weights. A new run loads them (step 1 at a vanishing LR
    keeps them to 1e-6; the seeded init a run without init_from starts from is elsewhere), and a checkpoint of
    another model config is refused naming the keys."""
    from wamcore.config import apply_overrides

    from latentwam.config import experiment_from_dict
    from latentwam.train import TrainingError, run

    state = load_checkpoint(imported_run)
    settings = ["train.global_batch_size=4", "train.micro_batch_size=2", "data.num_workers=0", "train.max_steps=1",
                "train.lr=1e-12", "train.min_lr=0.0", "train.precision=fp32", "train.checkpoint_every=1000"]
    experiment = experiment_from_dict(apply_overrides(state["config"], [*settings, f"train.init_from={imported_run}"]))
    tuned = load_checkpoint(run(experiment, trainer_cache[0], tmp_path / "tuned", progress=False).checkpoint)
    for k, v in state["model"].items():
        torch.testing.assert_close(tuned["model"][k], v, rtol=0, atol=1e-6, msg=k)
    torch.manual_seed(experiment.train.seed)  # what a run without init_from starts from: the seeded init
    seeded = build_model(experiment.model, load_weights=False).state_dict()
    assert not torch.allclose(seeded["dino_projector.0.weight"], state["model"]["dino_projector.0.weight"])
    wrong = experiment_from_dict(apply_overrides(state["config"], [*settings, f"train.init_from={trained_run}"]))
    with pytest.raises(TrainingError, match=r"train\.init_from: .*another config .*model\.variant"):
        run(wrong, trainer_cache[0], tmp_path / "wrong", progress=False)
