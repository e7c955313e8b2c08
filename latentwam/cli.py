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
