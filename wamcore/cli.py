"""Shared CLI plumbing: a click group that turns library errors into one clear line and exit code 2.

Library code raises typed errors rooted in builtins (ValueError, OSError, KeyError, RuntimeError); users see
``<prog>: error: <message>`` instead of a traceback. click's own control flow (``--help`` exits, usage errors,
Ctrl-C) passes through untouched: ``click.exceptions.Exit`` is a RuntimeError subclass in click 8.2+.
"""

from __future__ import annotations

import sys
from typing import Any

import click


class ErrorReportingGroup(click.Group):
    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except (ValueError, OSError, KeyError, RuntimeError) as exc:
            if isinstance(exc, (click.ClickException, click.exceptions.Exit, click.exceptions.Abort)):
                raise
            click.echo(f"{ctx.info_name or self.name}: error: {exc}", err=True)
            sys.exit(2)
