"""City recipes: one TOML file per city under ``datasets/`` (``datasets/helsinki.toml`` is an example),
parsed into a validated :class:`Recipe`.

A recipe says where (the region), from what (the tile source and zoom) and how (snapshot size, stride,
seed). Its modules, bottom first: value checks (:mod:`.checks`), the region and its viewpoint grid
(:mod:`.region`), one dataclass per table (:mod:`.settings`), the whole recipe and the checks that span its
tables (:mod:`.city`), and reading the file (:mod:`.load`). The names below are the recipe's interface.
"""

from pipeline.recipe.checks import is_http_url, is_sha256
from pipeline.recipe.city import Recipe
from pipeline.recipe.load import (
    DATASETS_DIR,
    EXTRACT_REGION,
    available_cities,
    load_recipe,
    parse_recipe,
    recipe_path,
)
from pipeline.recipe.region import GridRow, Region, RegionTable, grid_shape, viewpoint_rows
from pipeline.recipe.settings import (
    EMBEDDED,
    ClassifySettings,
    LimitSettings,
    OccupancySettings,
    PairsSettings,
    PreviewSettings,
    ShardSettings,
    SnapshotSettings,
    SplitSettings,
    TileSettings,
)

__all__ = [
    "DATASETS_DIR",
    "EMBEDDED",
    "EXTRACT_REGION",
    "ClassifySettings",
    "GridRow",
    "LimitSettings",
    "OccupancySettings",
    "PairsSettings",
    "PreviewSettings",
    "Recipe",
    "Region",
    "RegionTable",
    "ShardSettings",
    "SnapshotSettings",
    "SplitSettings",
    "TileSettings",
    "available_cities",
    "grid_shape",
    "is_http_url",
    "is_sha256",
    "load_recipe",
    "parse_recipe",
    "recipe_path",
    "viewpoint_rows",
]
