"""The one settings reader: a city recipe on a ``base`` recipe takes the base's tables and replaces its own
keys, keeps its own name, and a chain that runs round is refused, as for run configs
(tests/test_hmp_config)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.base.errors import RecipeError
from pipeline.recipe import DATASETS_DIR, load_recipe


def test_a_recipe_on_a_base_replaces_only_its_own_keys(tmp_path: Path) -> None:
    base = load_recipe("helsinki")
    variant = tmp_path / "helsinki-coarse.toml"
    variant.write_text(f'base = "{DATASETS_DIR / "helsinki.toml"}"\n[snapshot]\nstride_m = 400.0\n')
    recipe = load_recipe(variant)
    assert recipe.snapshot.stride_m == 400.0 != base.snapshot.stride_m
    assert recipe.snapshot.size_m == base.snapshot.size_m
    assert (recipe.region, recipe.tiles, recipe.pairs) == (base.region, base.tiles, base.pairs)


def test_a_recipe_keeps_its_own_name_not_its_bases(tmp_path: Path) -> None:
    """A variant that inherited ``name`` would write into its base's data folder."""
    variant = tmp_path / "helsinki-variant.toml"
    variant.write_text(f'base = "{DATASETS_DIR / "helsinki.toml"}"\n')
    recipe = load_recipe(variant)
    assert recipe.name == "helsinki-variant"
    assert recipe.description == ""


def test_a_base_by_name_is_a_shipped_recipe(tmp_path: Path) -> None:
    variant = tmp_path / "mine.toml"
    variant.write_text('base = "helsinki"\nseed = 7\n')
    assert load_recipe(variant).region == load_recipe("helsinki").region
    assert load_recipe(variant).seed == 7


@pytest.mark.parametrize(
    ("files", "message"),
    [
        ({"a.toml": 'base = "b.toml"\n', "b.toml": 'base = "a.toml"\n'}, "cycle"),
        ({"a.toml": "base = [1]\n"}, "must be a name or a .toml path"),
        ({"a.toml": 'base = "no-such-city"\n'}, "available cities: .*helsinki"),
        ({"a.toml": 'base = "b.toml"\n', "b.toml": b"\xff\xfe"}, "not UTF-8"),
    ],
)
def test_bad_bases_are_refused_with_one_line(
    tmp_path: Path, files: dict[str, str | bytes], message: str
) -> None:
    for name, text in files.items():
        (tmp_path / name).write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(RecipeError, match=message):
        load_recipe(tmp_path / "a.toml")
