"""`wam-train`: command-line entry point of the Latent-WAM model and trainer. Only parses arguments and calls
library code. Library errors (rooted in builtin exception types) become one clear line and exit code 2.
"""

from __future__ import annotations

import sys

import click


class _Group(click.Group):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (ValueError, OSError, KeyError, RuntimeError) as exc:
            if isinstance(exc, click.ClickException):
                raise
            click.echo(f"wam-train: error: {exc}", err=True)
            sys.exit(2)


@click.group(cls=_Group)
def main() -> None:
    """Train, evaluate and export the Latent-WAM planner from a wam-cache feature cache."""


# Commands are defined below, one per sub-command; each only parses arguments and calls latentwam code.


@main.command("model-summary")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), required=True, help="Experiment YAML.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config override, e.g. model.encoder.backbone=vits14.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object of integer parameter counts.")
def model_summary(config_path: str, overrides: tuple[str, ...], as_json: bool) -> None:
    """Parameters per module of the configured model (built on the meta device: instant, no weights)."""
    import json

    from latentwam.config import load_experiment
    from latentwam.model.summary import format_summary, summarize

    summary = summarize(load_experiment(config_path, overrides).model)
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))
