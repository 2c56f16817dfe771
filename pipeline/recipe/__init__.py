"""City recipes: one TOML file per city under ``datasets/`` (``datasets/helsinki.toml`` is an example),
parsed into a validated :class:`Recipe`.

A recipe says where (the region), from what (the tile source and zoom) and how (snapshot size, stride,
seed). Its modules, bottom first: value checks (:mod:`.checks`), the region and its viewpoint grid
(:mod:`.region`), one dataclass per table (:mod:`.settings`), the whole recipe and the checks that span its
tables (:mod:`.city`), and reading the file (:mod:`.load`). The names here are how the rest of the pipeline
finds and reads a recipe; a table's own class is imported from its module.
"""

from pipeline.recipe.city import Recipe
from pipeline.recipe.load import (
    DATASETS_DIR,
    EXTRACT_REGION,
    available_cities,
    load_recipe,
    parse_recipe,
    recipe_path,
)

__all__ = [
    "DATASETS_DIR",
    "EXTRACT_REGION",
    "Recipe",
    "available_cities",
    "load_recipe",
    "parse_recipe",
    "recipe_path",
]
