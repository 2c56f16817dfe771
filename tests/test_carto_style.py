"""Preparing carto's style offline and label-free, and the stack's clear refusals (no root or apt needed)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import shapely

from pipeline.base.errors import TileServerError
from pipeline.tileserver.carto import stack
from pipeline.tileserver.carto.offline_style import external_tables, prepare_style

STYLE = """<?xml version="1.0" encoding="utf-8"?>
<!DOCTYPE Map[]>
<Map font-directory="fonts" srs="+proj=merc">
  <FontSet name="fontset-0"><Font face-name="Noto Sans Regular" /></FontSet>
  <Style name="landcover"><Rule><PolygonSymbolizer fill="#e0dfdf" /></Rule>
    <Rule><PolygonPatternSymbolizer file="patterns/allotments.svg" /></Rule></Style>
  <Style name="trees"><Rule><MarkersSymbolizer fill="#90c17b" /></Rule>
    <Rule><MarkersSymbolizer file="symbols/tree.svg" /></Rule></Style>
  <Style name="labels"><Rule><TextSymbolizer>[name]</TextSymbolizer>
    <ShieldSymbolizer file="symbols/x.svg" /></Rule></Style>
  <Layer name="landcover"><StyleName>landcover</StyleName>
    <Datasource><Parameter name="table">(SELECT way FROM planet_osm_polygon) AS x</Parameter>
    <Parameter name="dbname">gis</Parameter></Datasource></Layer>
  <Layer name="trees"><StyleName>trees</StyleName>
    <Datasource><Parameter name="dbname">gis</Parameter></Datasource></Layer>
  <Layer name="text-point"><StyleName>labels</StyleName></Layer>
  <Layer name="icesheet-outlines"><StyleName>landcover</StyleName>
    <Datasource><Parameter name="table">(SELECT way, ice_edge FROM icesheet_outlines) AS x</Parameter>
    </Datasource></Layer>
</Map>
"""


def test_style_is_label_free_offline_and_points_at_our_database(tmp_path: Path) -> None:
    (tmp_path / "symbols").mkdir()
    (tmp_path / "symbols" / "tree.svg").write_text("<svg/>")  # present; patterns/ is not (as in Debian)
    source = tmp_path / "carto.xml"
    source.write_text(STYLE)
    report = prepare_style(
        source, tmp_path / "out.xml", "gis_helsinki", tmp_path / "symbols", ["icesheet_outlines"]
    )
    root = ET.parse(tmp_path / "out.xml").getroot()
    tags = {element.tag for element in root.iter()}
    assert not tags & {"TextSymbolizer", "ShieldSymbolizer", "FontSet", "PolygonPatternSymbolizer"}
    assert "font-directory" not in root.attrib
    assert [layer.get("name") for layer in root.findall("Layer")] == ["landcover", "trees"]
    assert report.layers_removed == ["text-point", "icesheet-outlines"]
    markers = root.findall(".//MarkersSymbolizer")
    assert len(markers) == 2  # the canopy circle (no file) and the symbol whose file exists
    assert {p.text for p in root.iter("Parameter") if p.get("name") == "dbname"} == {"gis_helsinki"}
    assert report.removed["PolygonPatternSymbolizer (file missing)"] == 1


def test_external_tables_are_read_from_carto_s_list(tmp_path: Path) -> None:
    listing = tmp_path / "external-data.yml"
    listing.write_text(
        "settings:\n  database: gis\nsources:\n  water_polygons:\n    type: shp\n"
        "  icesheet_outlines:\n    type: shp\nother:\n  x: 1\n"
    )
    assert external_tables(listing) == ["water_polygons", "icesheet_outlines"]


def test_refuses_without_root_or_apt(monkeypatch) -> None:
    monkeypatch.setattr(stack.os, "geteuid", lambda: 1000)
    with pytest.raises(TileServerError, match="must run as root"):
        stack.check_prerequisites()
    monkeypatch.setattr(stack.os, "geteuid", lambda: 0)
    monkeypatch.setattr(stack.shutil, "which", lambda tool: None)
    with pytest.raises(TileServerError, match="apt-get not found"):
        stack.check_prerequisites()


def test_refuses_a_missing_extract(tmp_path: Path) -> None:
    with pytest.raises(TileServerError, match="no file"):
        stack.up(tmp_path / "nowhere.osm.pbf", 8080, tmp_path)


def test_the_ocean_tables_are_filled_with_the_extract_s_sea() -> None:
    sea = [shapely.to_wkb(shapely.box(0, 0, 10, 10)), shapely.to_wkb(shapely.box(20, 0, 30, 5))]
    sql = stack.ocean_sql(sea).splitlines()
    for table in ("water_polygons", "simplified_water_polygons"):
        inserts = [s for s in sql if s.startswith(f"INSERT INTO {table} ")]
        assert [bytes.fromhex(s.split("'\\x")[1].split("'")[0]) for s in inserts] == sea
        assert f"CREATE TABLE IF NOT EXISTS {table} (way geometry(Geometry, 3857));" in sql
    assert not [s for s in stack.ocean_sql([]).splitlines() if s.startswith("INSERT")]  # inland: empty tables
