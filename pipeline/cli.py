"""`wam-cache`: command-line entry point of the cache pipeline. Only parses arguments and calls library code.

Library errors (all rooted in builtin exception types) become one clear line on stderr and exit code 2.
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
            click.echo(f"wam-cache: error: {exc}", err=True)
            sys.exit(2)


@click.group(cls=_Group)
def main() -> None:
    """Build, inspect and verify Latent-WAM feature caches from NAVSIM/OpenScene logs."""


# Commands are defined below, one per sub-command; each only parses arguments and calls pipeline/cache code.
