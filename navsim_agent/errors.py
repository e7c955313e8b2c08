"""Typed errors of the NAVSIM agent: ValueErrors naming the file, camera or field and what was expected."""

from __future__ import annotations

from pathlib import Path


class AgentError(ValueError):
    """The agent cannot be set up: its checkpoint, trajectory sampling or model does not fit NAVSIM's use."""

    def __init__(self, message: str, *, path: str | Path | None = None):
        self.path = str(path) if path is not None else None
        super().__init__(f"{self.path}: {message}" if self.path else message)


class AgentInputError(AgentError):
    """An AgentInput (or the log it is built from) lacks what the agent plans from: a camera's image, a
    finite ego status, enough history frames."""
