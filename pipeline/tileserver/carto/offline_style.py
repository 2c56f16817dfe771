"""Make Debian's compiled openstreetmap-carto ``style.xml`` label-free and usable offline.

- Every TextSymbolizer and ShieldSymbolizer goes (the paper's maps carry no labels), and with them the
  font sets, which only labels use.
- Symbolizers whose image file is not on disk go: Debian ships carto's ``symbols/`` but not its
  ``patterns/``, so allotment, cemetery, orchard, … hatchings are not drawn (their fill colours are).
- Rules, styles and layers left empty go.
- Every PostGIS datasource is pointed at our database.

Of the internet-only tables (:func:`external_tables`), the ocean ones are made in the database from the
extract's own coastline, as the embedded server makes its sea (:mod:`pipeline.tileserver.coastline`), so
both servers draw the same sea; the layers of the others (ice sheets, country borders, nothing a z20 map
shows) are dropped.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

CARTO_STYLE = Path("/usr/share/openstreetmap-carto/style.xml")
CARTO_COMMON = Path("/usr/share/openstreetmap-carto-common")
LABEL_SYMBOLIZERS = ("TextSymbolizer", "ShieldSymbolizer")
IMAGE_SYMBOLIZERS = (
    "PolygonPatternSymbolizer",
    "LinePatternSymbolizer",
    "MarkersSymbolizer",
    "PointSymbolizer",
)


@dataclass(frozen=True)
class StyleReport:
    """What the preparation removed, for the log."""

    removed: dict[str, int]
    layers_kept: int
    layers_removed: list[str]


def external_tables(external_data_yml: Path = CARTO_COMMON / "external-data.yml") -> list[str]:
    """The tables carto fills from internet downloads: the keys under ``sources:`` (no YAML parser needed)."""
    names, in_sources = [], False
    for line in external_data_yml.read_text().splitlines():
        if line.startswith("sources:"):
            in_sources = True
        elif in_sources and (match := re.fullmatch(r"  ([a-z0-9_]+):\s*", line)):
            names.append(match.group(1))
        elif in_sources and line and not line.startswith(" "):
            in_sources = False
    return names


OCEAN_TABLES = ("water_polygons", "simplified_water_polygons")
"""External tables filled with the extract's sea (only a ``way`` column, which is all their layers read)."""


def prepare_style(
    source: Path, target: Path, dbname: str, symbols_dir: Path, missing_tables: Sequence[str] = ()
) -> StyleReport:
    """Write the label-free offline style to ``target``, with ``symbols/`` resolved via ``symbols_dir``;
    layers that read one of ``missing_tables`` (ice sheets, country borders: none at z20) are dropped."""
    tree = ET.parse(source)
    root = tree.getroot()
    reads_missing = (
        re.compile(r"\b(" + "|".join(map(re.escape, missing_tables)) + r")\b") if missing_tables else None
    )
    removed: Counter[str] = Counter()
    for fontset in root.findall("FontSet"):
        root.remove(fontset)
        removed["FontSet"] += 1
    root.attrib.pop("font-directory", None)
    base = symbols_dir.parent
    for style in root.findall("Style"):
        for rule in style.findall("Rule"):
            for symbolizer in list(rule):
                tag = symbolizer.tag
                file = symbolizer.get("file")
                missing_file = tag in IMAGE_SYMBOLIZERS and file is not None and not (base / file).is_file()
                if tag in LABEL_SYMBOLIZERS or missing_file:
                    rule.remove(symbolizer)
                    removed[tag if not missing_file else f"{tag} (file missing)"] += 1
            if not any(child.tag.endswith("Symbolizer") for child in rule):
                style.remove(rule)
                removed["empty Rule"] += 1
        if not style.findall("Rule"):
            root.remove(style)
            removed["empty Style"] += 1
    styles = {style.get("name") for style in root.findall("Style")}
    layers_removed = []
    for layer in root.findall("Layer"):
        for name in layer.findall("StyleName"):
            if name.text not in styles:
                layer.remove(name)
        tables = " ".join(p.text or "" for p in layer.iter("Parameter") if p.get("name") == "table")
        if not layer.findall("StyleName") or (reads_missing and reads_missing.search(tables)):
            root.remove(layer)
            layers_removed.append(layer.get("name", "?"))
            continue
        for parameter in layer.iter("Parameter"):
            if parameter.get("name") == "dbname":
                parameter.text = dbname
    target.parent.mkdir(parents=True, exist_ok=True)
    tree.write(target, encoding="utf-8", xml_declaration=True)
    return StyleReport(dict(removed), len(root.findall("Layer")), layers_removed)
