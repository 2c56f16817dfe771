"""What a stage is to the runner: a :class:`Stage` lists its work items, names the settings they depend on
and does one item at a time; a :class:`StageContext` is all it may read."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from pipeline.recipe import Recipe


@dataclass(frozen=True)
class StageContext:
    """What a stage may read: the recipe, the city's data folder and its upstream stages' done items."""

    recipe: Recipe
    city_dir: Path
    upstream_done: dict[str, dict[str, list[str]]] = field(default_factory=dict)
    """Done items of the upstream stages, for ``Stage.items``; empty in ``run_item`` (not sent to workers)."""
    workers: int = 1
    """Items that run at once (so that a stage can share a budget, e.g. requests in flight, among them)."""

    def stage_dir(self, stage: str) -> Path:
        """``data/<city>/<stage>/``."""
        return self.city_dir / stage

    def cache_dir(self, name: str) -> Path:
        """``data/<city>/cache/<name>/``: what stages keep between runs besides their outputs (tiles)."""
        return self.city_dir / CACHE / name


CACHE = "cache"
"""The city folder's cache, shared by stages; a killed worker's temporaries there are swept like outputs'."""


class Stage:
    """A stage's job wrapper. Subclasses set ``name`` and implement the three methods that raise."""

    name: ClassVar[str]
    version: ClassVar[int] = 1
    """Bump when a code change alters the outputs: it changes the fingerprint, so old items are redone."""
    upstream: ClassVar[tuple[str, ...]] = ()
    summary_files: ClassVar[tuple[str, ...]] = ()
    """Files that ``finish`` writes in the stage's folder: removed with the outputs when settings change."""

    def settings(self, recipe: Recipe) -> dict[str, Any]:
        """The recipe settings this stage's outputs depend on (JSON-serialisable)."""
        raise NotImplementedError

    def items(self, ctx: StageContext) -> dict[str, Any]:
        """Work items: id -> payload (picklable, with a stable ``repr``, which is digested), in order."""
        raise NotImplementedError

    def environment(self, ctx: StageContext) -> AbstractContextManager[Any]:
        """Set-up shared by the items of one run (e.g. a tile server); entered only if work is pending."""
        return nullcontext(None)

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        """Do one item, write its outputs atomically and return their paths, the one that makes the others
        readable first (a manifest): outputs of old settings are removed in this order."""
        raise NotImplementedError

    def finish(self, ctx: StageContext, done: dict[str, list[str]]) -> None:
        """After a run of the stage: e.g. a summary over all its done items (default: nothing)."""
