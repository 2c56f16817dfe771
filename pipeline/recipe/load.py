"""Reading a recipe: ``datasets/<city>.toml`` (or a path) into a validated
:class:`~pipeline.recipe.city.Recipe`.

Parsing reads the TOML file and nothing else; every problem is a :class:`~pipeline.base.errors.RecipeError`
naming the key, the value found and what is allowed. Finding (or downloading) the extract that ``tiles.osm``
names is a separate step after parsing: :func:`pipeline.tileserver.extracts.resolve_extract`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

from pipeline.base import tables
from pipeline.base.errors import RecipeError
from pipeline.base.tables import InvalidSetting
from pipeline.base.toml_files import read_settings
from pipeline.recipe.city import Recipe
from pipeline.recipe.region import Region, RegionTable
from pipeline.recipe.settings import TABLES

DATASETS_DIR = Path(__file__).resolve().parent.parent.parent / "datasets"
EXTRACT_REGION = "extract"
"""``region = "extract"``: the region is the header box of the recipe's OSM extract."""
T = TypeVar("T")

_TOP_LEVEL = {"name", "description", "seed", "region", *TABLES}
OWN_KEYS = frozenset({"name", "description"})
"""What a recipe does not take from its base: its name (the folder it writes) and what it says it is."""


def recipe_path(city: str) -> Path:
    """``helsinki`` -> ``datasets/helsinki.toml``; a path to a ``.toml`` file is returned as is."""
    candidate = Path(city)
    if candidate.suffix == ".toml":
        return candidate
    return DATASETS_DIR / f"{city}.toml"


def available_cities() -> list[str]:
    """Names of the recipes shipped under ``datasets/``."""
    return sorted(p.stem for p in DATASETS_DIR.glob("*.toml"))


def load_recipe(city: str | Path) -> Recipe:
    """Read and validate a recipe by city name or path, over its ``base`` recipe if it names one (the
    extract it names is not looked at)."""
    path = recipe_path(str(city))
    missing = f"no recipe here; available cities: {', '.join(available_cities())}"
    raw = read_settings(path, recipe_path, RecipeError, missing, own=OWN_KEYS)
    return parse_recipe(raw, path)


def parse_recipe(raw: dict[str, Any], path: Path) -> Recipe:
    """Validate a recipe already parsed from TOML; ``path`` locates relative files and names errors."""
    where = str(path)
    tables.reject_unknown(raw, _TOP_LEVEL, where, "", RecipeError)
    region = _region(_require(raw, "region", where), where)
    settings: dict[str, Any] = {
        name: _table(cls, raw.get(name, {}), where, name) for name, cls in TABLES.items()
    }
    try:
        return Recipe(
            name=_typed(raw.get("name", path.stem), str, where, "name"),
            path=path,
            region=region,
            description=_typed(raw.get("description", ""), str, where, "description"),
            seed=_typed(raw.get("seed", 0), int, where, "seed"),
            **settings,
        )
    except InvalidSetting as exc:
        raise RecipeError(where, exc.key, exc.message) from exc


def _region(raw: Any, where: str) -> Region | None:
    """The ``[region]`` table, or ``region = "extract"`` (``None``: the extract's box, known once found)."""
    if isinstance(raw, str):
        if raw != EXTRACT_REGION:
            raise RecipeError(where, "region", f"{raw!r}: a table, or the string {EXTRACT_REGION!r}")
        return None
    return _table(RegionTable, raw, where, "region").region()


def _require(raw: dict[str, Any], key: str, where: str) -> Any:
    if key not in raw:
        raise RecipeError(where, key, "is missing")
    return raw[key]


def _typed(value: Any, expected: Any, where: str, key: str) -> Any:
    return tables.typed_value(value, expected, where, key, RecipeError)


def _table(cls: type[T], raw: Any, where: str, section: str) -> T:
    return tables.settings_table(cls, raw, where, section, RecipeError)
