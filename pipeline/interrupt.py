"""Ctrl-C of a build or a release import (``wam-cache build`` / ``import-release``): what was kept and how to go
on. A shard is marked done only after it is written whole, so the done shards stay in the store and the same
command run again skips them."""

from __future__ import annotations

from cache.location import CacheLocation
from cache.shard_writer import CacheWriter


class BuildInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped a build. A shard is marked done only after it is written whole, so the done
    shards stay in the store and the same command run again skips them. ``shards_done`` / ``shards_total``
    are None when the store did not exist yet. ``str()`` says what was kept and how to go on."""

    def __init__(self, out: str, shards_done: int | None, shards_total: int | None):
        super().__init__(out, shards_done, shards_total)
        self.out, self.shards_done, self.shards_total = out, shards_done, shards_total

    def __str__(self) -> str:
        if self.shards_total is None:
            return f"before the store {self.out} was created; run the same command again to start"
        if self.shards_done == self.shards_total:
            return (f"all {self.shards_total} shards of {self.out} are done, the cache is not finalized; run the "
                    f"same command again (or `wam-cache finalize {self.out}`) to finish it")
        return (f"{self.shards_done}/{self.shards_total} shards of {self.out} are done and kept; run the same "
                "command again to resume")


def interrupted(out: CacheLocation) -> BuildInterrupted:
    """The ``BuildInterrupted`` of the store at ``out``: its done and total shards, or None before it exists."""
    try:
        writer = CacheWriter(out)
    except (ValueError, OSError):  # no store yet: interrupted while planning (or before create_store ended)
        return BuildInterrupted(out.display(), None, None)
    return BuildInterrupted(out.display(), len(writer.done_shards()), writer.num_shards)
