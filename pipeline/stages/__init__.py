"""The pipeline's stages, one module each, in the order they run."""

from __future__ import annotations

from pipeline.jobs.stage import Stage
from pipeline.stages.card import CardStage
from pipeline.stages.classify import ClassifyStage
from pipeline.stages.fetch import FetchStage
from pipeline.stages.filter import FilterStage
from pipeline.stages.occupancy import OccupancyStage
from pipeline.stages.pairs import PairsStage
from pipeline.stages.previews import PreviewsStage
from pipeline.stages.shards import ShardsStage
from pipeline.stages.splits import SplitsStage
from pipeline.stages.viewpoints import ViewpointsStage


def all_stages() -> list[Stage]:
    """Every stage, in pipeline order."""
    return [
        ViewpointsStage(),
        FetchStage(),
        ClassifyStage(),
        OccupancyStage(),
        FilterStage(),
        PreviewsStage(),
        PairsStage(),
        ShardsStage(),
        SplitsStage(),
        CardStage(),
    ]
