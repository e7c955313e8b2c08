"""`wam-train`: command-line entry point of the Latent-WAM model and trainer. Only parses arguments and calls
library code. Library errors (rooted in builtin exception types, and in the package roots named below) become
one clear line and exit code 2.
"""

from __future__ import annotations

import click

from wamcore.cli import ErrorReportingGroup
from wamcore.logs import setup_logging


# The root error of every package this CLI runs (by name: `--help` imports none of them).
PACKAGE_ERRORS = ("latentwam.errors.LatentWAMError", "cache.errors.CacheError", "navsim_io.errors.NavsimInputError")


@click.group(cls=ErrorReportingGroup, package_errors=PACKAGE_ERRORS)
def main() -> None:
    """Train, evaluate and export the Latent-WAM planner from a wam-cache feature cache."""


# Commands are defined below, one per sub-command; each only parses arguments and calls latentwam code.


@main.command("model-summary")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), required=True, help="Experiment YAML.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Config override, e.g. model.encoder.backbone=vits14.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object of integer parameter counts (and "
              "the --flops report).")
@click.option("--flops", "with_flops", is_flag=True, help="Also count FLOPs per sample of a training step and of "
              "planning, by module (meta device, a few seconds); with --json under the key \"flops\".")
def model_summary(config_path: str, overrides: tuple[str, ...], as_json: bool, with_flops: bool) -> None:
    """Parameters (and with --flops FLOPs per sample) per module of the configured model, built on the meta
    device: no memory, no weights."""
    import json

    from latentwam.config import load_experiment
    from latentwam.model.flops import flop_report, format_flops
    from latentwam.model.summary import format_summary, summarize

    experiment = load_experiment(config_path, overrides)
    summary = summarize(experiment.model)
    report = flop_report(experiment.model, experiment.loss) if with_flops else None
    if as_json:
        payload: dict[str, object] = {**summary, **({"flops": report.as_dict()} if report is not None else {})}
        click.echo(json.dumps(payload, indent=2))
        return
    click.echo(format_summary(summary))
    if report is not None:
        click.echo("\nFLOPs per sample (matrix products; training = forward + losses + backward + EMA target)")
        click.echo(format_flops(report))


# ---- training, evaluation, export, pictures (latentwam.train / evaluate / submission / visualize) ---------------


@main.command("run")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="Experiment YAML (with --resume: "
              "optional, must match the checkpoint's config except runtime fields).")
@click.option("--cache", required=True, type=click.Path(), help="wam-cache store to train on.")
@click.option("--out", default=None, type=click.Path(),
              help="Run directory (default $NAVSIM_EXP_ROOT/runs/<config name>; runs/<config name> when unset).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Config override, e.g. train.max_steps=100.")
@click.option("--resume", is_flag=True, help="Continue exactly from the latest checkpoint in --out.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar, and warnings only (no info lines).")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default=None,
              help="Sets train.device (default: the config's): auto, cpu, or cuda (a torchrun rank's own GPU).")
def run_cmd(config_path, cache, out, overrides, resume, quiet, device) -> None:
    """Train Latent-WAM on a cache (one process, or one rank of torchrun: `torchrun --nproc_per_node N -m
    latentwam.cli run ...`). Checkpoints and metrics.jsonl go to --out."""
    from pathlib import Path

    from latentwam.checkpoint import load_checkpoint
    from latentwam.config import experiment_from_dict, load_experiment
    from wamcore.config import apply_overrides

    if quiet:
        setup_logging("wam-train", "quiet")
    overrides = (*overrides, f"train.device={device}") if device else overrides
    if config_path is None:
        if not (resume and out):
            raise click.UsageError("--config is required (it may be left out only with --resume and --out)")
        recorded = load_checkpoint(Path(out) / "checkpoints")["config"]
        experiment = experiment_from_dict(apply_overrides(recorded, overrides))
    else:
        experiment = load_experiment(config_path, overrides)
    from latentwam.train import run
    from wamcore.paths import default_run_dir

    out = out or default_run_dir(experiment.name)
    result = run(experiment, cache, out, resume=resume, progress=not quiet)
    if result.checkpoint:
        state = "finished" if result.finished else f"stopped at step {result.step}; continue with --resume"
        click.echo(f"{state}: {result.step}/{result.total_steps} steps, checkpoint {result.checkpoint}", err=True)
        if result.val:
            click.echo("validation: " + ", ".join(f"{k.removeprefix('val/')} {v:.4g}" for k, v in result.val.items()),
                       err=True)


@main.command("eval")
@click.option("--checkpoint", required=True, type=click.Path(), help="Checkpoint file or run directory (latest).")
@click.option("--cache", required=True, type=click.Path(), help="Cache to evaluate on (e.g. the held-out logs).")
@click.option("--subset", type=click.Choice(["all", "val", "train"]), default="all", show_default=True,
              help="all samples, or the held-out (val) / training logs of the checkpoint's data config.")
@click.option("--batch-size", default=8, show_default=True, type=click.IntRange(min=1))
@click.option("--device", default="auto", show_default=True,
              help="auto (cuda when torch sees a GPU), cpu, cuda, cuda:N.")
@click.option("--workers", default=0, show_default=True, type=click.IntRange(min=0), help="DataLoader workers.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (model, constant_velocity, "
              "images_grey, images_shuffled, vision_reliance, ego_mlp, num_samples, by_scene_kind, navsim_style).")
@click.option("--no-vision-check", is_flag=True, help="Skip the planner's runs with grey crops and with other "
              "samples' crops (images_grey, images_shuffled, vision_reliance).")
@click.option("--fit-ego-baseline", "ego_cache", type=click.Path(), default=None, metavar="TRAIN_CACHE",
              help="Fit the ego-status MLP baseline on this (training) cache and report it (ego_mlp) "
                   "[default: the checkpoint's training cache, where it is on this machine].")
@click.option("--no-ego-baseline", is_flag=True, help="Skip the ego-status MLP baseline.")
@click.option("--metric-cache", type=click.Path(file_okay=False), default=None,
              help="Metric cache of the same split (`wam-cache metric-cache`): adds the NAVSIM-style score and "
                   "its sub-scores for every planner (navsim_style), per scene kind and, on the embedded world, "
                   "per world event (docs/driving_score.md).")
@click.option("--render-worst", default=0, show_default=True, type=click.IntRange(min=0), metavar="N",
              help="Draw the model's N worst samples of every scene kind (and world event) into --out: crops, a "
                   "bird's-eye view with every planner's trajectory and the map, the sub-scores.")
@click.option("--out", type=click.Path(file_okay=False), default=None, help="Folder of the --render-worst pictures.")
def eval_cmd(checkpoint, cache, subset, batch_size, device, workers, as_json, no_vision_check, ego_cache,
             no_ego_baseline, metric_cache, render_worst, out) -> None:
    """Open-loop L2 at 1-4 s, ADE/FDE, heading error, per command and ego-status decoder accuracy, beside the
    constant-velocity baseline and an ego-status-only MLP on the same samples; how much worse the planner gets
    without its cameras."""
    import json

    from latentwam.evaluate import evaluate, format_report

    r = evaluate(checkpoint, cache, subset=subset, batch_size=batch_size, device=device, num_workers=workers,
                 vision_check=not no_vision_check, ego_baseline_cache=ego_cache,
                 fit_ego_baseline=not no_ego_baseline, metric_cache=metric_cache, render_worst=render_worst,
                 render_out=out)
    click.echo(json.dumps(r, indent=1) if as_json else format_report(r))
    if render_worst and not as_json:
        click.echo(f"{len(r['render_worst'])} pictures of the worst samples in {out}", err=True)


@main.command("predict")
@click.option("--checkpoint", required=True, type=click.Path(), help="Checkpoint file or run directory (latest).")
@click.option("--cache", required=True, type=click.Path(), help="Cache of the first-stage (original) scenes.")
@click.option("--second-stage-cache", type=click.Path(), help="Cache of the synthetic (stage-two) scenes, if any.")
@click.option("--out", required=True, type=click.Path(dir_okay=False),
              help="Output pickle (NAVSIM expects submission.pkl).")
@click.option("--team-name", default="Latent-WAM", show_default=True)
@click.option("--authors", default="", help="Comma-separated author names.")
@click.option("--email", default="")
@click.option("--institution", default="")
@click.option("--country", "country_region", default="", help='Value of the "country / region" field.')
@click.option("--batch-size", default=8, show_default=True, type=click.IntRange(min=1))
@click.option("--device", default="auto", show_default=True,
              help="auto (cuda when torch sees a GPU), cpu, cuda, cuda:N.")
def predict_cmd(checkpoint, cache, second_stage_cache, out, team_name, authors, email, institution, country_region,
                batch_size, device) -> None:
    """Write a NAVSIM v2 submission pickle of the planner's trajectories (loadable with numpy 1.x)."""
    from pathlib import Path

    from latentwam.evaluate import predict
    from latentwam.submission import write_submission

    first = predict(checkpoint, cache, batch_size=batch_size, device=device)
    second = predict(checkpoint, second_stage_cache, batch_size=batch_size, device=device) if second_stage_cache else {}
    names = [a.strip() for a in authors.split(",") if a.strip()]
    path = write_submission(out, first, second, team_name=team_name, authors=names, email=email,
                            institution=institution, country_region=country_region)
    click.echo(f"wrote {path}: {len(first)} first-stage and {len(second)} second-stage trajectories", err=True)
    if Path(out).name != "submission.pkl":
        click.echo("note: NAVSIM's leaderboard expects the file to be named submission.pkl", err=True)


@main.command("visualize")
@click.option("--checkpoint", required=True, type=click.Path(), help="Checkpoint file or run directory (latest).")
@click.option("--cache", required=True, type=click.Path())
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG file.")
@click.option("--sample", "samples", multiple=True,
              help="Sample index or token (repeatable; default: one per command).")
@click.option("--layers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Average over the last N encoder blocks.")
@click.option("--device", default="auto", show_default=True,
              help="auto (cuda when torch sees a GPU), cpu, cuda, cuda:N.")
def visualize_cmd(checkpoint, cache, out, samples, layers, device) -> None:
    """Scene-query attention maps over the camera crops (paper Fig. 4) as a PNG."""
    from latentwam.visualize import render_attention

    path = render_attention(checkpoint, cache, out, samples=samples or None, num_layers=layers, device=device)
    click.echo(f"wrote {path}", err=True)


@main.command("plot")
@click.argument("metrics", type=click.Path())
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG file.")
@click.option("--key", "keys", multiple=True, help="Series to draw (default: every loss term and val loss).")
def plot_cmd(metrics, out, keys) -> None:
    """Loss curves of a run (its metrics.jsonl, or the run directory) to a PNG."""
    from latentwam.visualize import plot_metrics

    click.echo(f"wrote {plot_metrics(metrics, out, keys or None)}", err=True)


# ---- the public Latent-WAM release's files (latentwam.released_checkpoint) -------------------------------------


@main.command("import-released")
@click.argument("weights", type=click.Path(dir_okay=False))
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="The release's config.json [default: the release's own values].")
@click.option("--sha256", default=None, metavar="HEX", help="Expected SHA-256 of the weights file, checked before "
              "anything is read from it.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="New run directory.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override on top of "
              "configs/released.yaml and config.json, for what config.json cannot say (e.g. model.encoder.depth=2).")
def import_released_cmd(weights, config_path, sha256, out, overrides) -> None:
    """A run directory (checkpoint step 0, model.variant released) from the public release's model.safetensors,
    strictly: every tensor by name, shape and dtype. Every command that takes --checkpoint loads it."""
    from latentwam.released_checkpoint import import_released

    done = import_released(weights, config_path, out, sha256=sha256, overrides=overrides)
    click.echo(f"wrote {done.checkpoint}: {done.num_tensors} tensors of {weights} (sha256 {done.sha256})", err=True)


@main.command("export-released")
@click.argument("checkpoint", type=click.Path())
@click.option("--out", required=True, type=click.Path(), help="model.safetensors to write (config.json beside it).")
def export_released_cmd(checkpoint, out) -> None:
    """The public release's model.safetensors and config.json of a released-variant checkpoint (a file, or a
    run directory's latest)."""
    from latentwam.released_checkpoint import export_released

    weights, config = export_released(checkpoint, out)
    click.echo(f"wrote {weights} and {config}", err=True)


if __name__ == "__main__":  # `python -m latentwam.cli` / `torchrun -m latentwam.cli` (keep this block last)
    main(prog_name="wam-train")  # its lines read as those of `wam-train`, under torchrun too
