"""The dataset browser: ``data/<city>/browser/index.html``, one page that works from ``file://`` (the card
stage writes it).

The region's viewpoint grid as it is on the map (row 0 the southernmost), each viewpoint coloured by what
became of it: kept with episodes, set aside for too little occupancy, kept but without a valid start-goal
pair, or not fetched; hovering names it with the reason and its occupied fraction. Clicking one opens it:
its episodes drawn on the map (the card's drawing: classes, obstacles hatched, a scale bar) with a key to
its dots and lines, each with its split and path length, and its preview (snapshot, classes, occupancy)
where the previews stage drew one. The histograms of the card follow. Nothing is fetched from a network
and nothing outside the folder is read: the CSS and JS are inline, and every picture is a file inside
``browser/`` (``maps/<id>.png``, and the previews and histograms linked or copied in as ``previews/`` and
``card/``), so that a copy of the folder alone shows everything.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

from pipeline.base import atomic
from pipeline.base.images import read_json, read_png, write_png
from pipeline.frozen.dataset import Dataset
from pipeline.stages.previews import GOAL_BGR, HATCH_BGR, PATH_BGR, START_BGR, draw_episodes

PAGE = "index.html"
THUMBNAIL_PX = 360
STATES = {
    "kept": ("#4e9a5b", "kept, with episodes"),
    "no pair": ("#e0a030", "kept, but no valid start-goal pair"),
    "below": ("#b8b8b8", "set aside: too little occupied"),
    "not fetched": ("#d9534f", "not fetched"),
}
"""Each viewpoint's state: its colour on the grid and its legend."""
HISTOGRAMS = ("occupancy.png", "paths.png")
"""The card's histograms (``shards/card/``) that the page shows."""


def css_colour(bgr: tuple[int, int, int]) -> str:
    """An OpenCV colour as CSS: the page's key names the drawing's own colours."""
    b, g, r = bgr
    return f"#{r:02x}{g:02x}{b:02x}"


def viewpoint_states(city_dir: Path) -> list[dict[str, Any]]:
    """Every viewpoint with what became of it, from the stages' outputs."""
    grid = read_json(city_dir / "viewpoints" / "viewpoints.json")["viewpoints"]
    summary = read_json(city_dir / "filter" / "summary.json")
    fractions, kept = summary["occupancy_fractions"], set(summary["kept"])
    out = []
    for v in grid:
        vid = v["id"]
        pairs = city_dir / "pairs" / f"{vid}.json"
        entry: dict[str, Any] = {
            "id": vid,
            "row": v["row"],
            "col": v["col"],
            "lat": v["lat"],
            "lon": v["lon"],
        }
        if vid not in fractions:
            entry |= {"state": "not fetched", "reason": "no snapshot (the fetch failed)"}
        elif vid not in kept:
            share = fractions[vid]
            entry |= {
                "state": "below",
                "reason": f"occupied {100 * share:.1f} % < {100 * summary['min_fraction']:g} %",
            }
        elif pairs.exists() and read_json(pairs)["dropped_reason"]:
            entry |= {"state": "no pair", "reason": read_json(pairs)["dropped_reason"]}
        else:
            entry |= {"state": "kept", "reason": ""}
        entry["fraction"] = fractions.get(vid)
        out.append(entry)
    return out


def write_browser(city_dir: Path, dataset: Dataset, title: str) -> list[Path]:
    """Write the page and its pictures into ``city_dir/browser``; returns the files written, page first.
    The page goes last, so that it never names a picture that is not there yet."""
    out = city_dir / "browser"
    states = {v["id"]: v for v in viewpoint_states(city_dir)}
    written = []
    for episodes in dataset.episodes_by_map():
        vid = episodes[0].map.map_id.rsplit("/", 1)[-1]
        raster = city_dir / "classify" / f"{vid}.png"
        classes = read_png(raster, colour=False) if raster.exists() else None
        picture = out / "maps" / f"{vid}.png"
        written.append(write_png(picture, draw_episodes(episodes, classes, THUMBNAIL_PX)))
        states[vid]["image"] = f"maps/{vid}.png"
        states[vid]["episodes"] = [
            {"id": e.episode_id, "split": e.split or "", "length_m": round(e.path_length_m, 1),
             "straight_m": round(e.euclidean_m, 1), "colour": css_colour(PATH_BGR[i % len(PATH_BGR)])}
            for i, e in enumerate(episodes)
        ]  # fmt: skip
    for vid, state in states.items():
        preview = city_dir / "previews" / f"{vid}.png"
        if preview.exists():
            state["preview"] = _carried(preview, out, f"previews/{vid}.png", written)
    card = city_dir / "shards" / "card"
    histograms = [_carried(card / n, out, f"card/{n}", written) for n in HISTOGRAMS if (card / n).exists()]
    page = out / PAGE
    atomic.write_bytes(page, page_html(title, list(states.values()), histograms).encode())
    return [page, *written]


def _carried(source: Path, out: Path, relative: str, written: list[Path]) -> str:
    """Link or copy ``source`` into the browser's folder as ``relative`` (appended to ``written``), and
    return the page's address of it: inside the folder, so that a copy of the folder alone shows it."""
    atomic.link_or_copy(source, out / relative)
    written.append(out / relative)
    return relative


def page_html(title: str, viewpoints: list[dict[str, Any]], histograms: list[str]) -> str:
    """The page: the grid, the panel a click fills, the legend and the histograms."""
    counts = {state: sum(v["state"] == state for v in viewpoints) for state in STATES}
    legend = "".join(
        f'<span class="key"><i style="background:{colour}"></i>{html.escape(text)} ({counts[state]})</span>'
        for state, (colour, text) in STATES.items()
    )
    colours = json.dumps({state: colour for state, (colour, _) in STATES.items()})
    marks = json.dumps({"start": css_colour(START_BGR), "goal": css_colour(GOAL_BGR)})
    data = json.dumps(viewpoints).replace("</", "<\\/")
    pictures = "".join(f'<img src="{h}" alt="{h}">' for h in histograms)
    return TEMPLATE.format(
        title=html.escape(title),
        legend=legend,
        colours=colours,
        marks=marks,
        hatch=css_colour(HATCH_BGR),
        data=data,
        pictures=pictures,
    )


TEMPLATE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font: 14px/1.4 system-ui, sans-serif; margin: 16px; color: #222; }}
main {{ display: flex; gap: 24px; align-items: flex-start; flex-wrap: wrap; }}
#grid rect {{ stroke: #fff; stroke-width: 0.5; cursor: pointer; }}
#grid rect.chosen {{ stroke: #000; stroke-width: 2; }}
.key {{ margin-right: 14px; white-space: nowrap; }}
.key i {{ display: inline-block; width: 12px; height: 12px; margin-right: 4px; vertical-align: -1px; }}
.key i.dot {{ border-radius: 50%; }}
.key i.line {{ height: 3px; width: 18px; vertical-align: 3px; }}
.key i.hatched {{ background: repeating-linear-gradient(135deg, {hatch} 0 2px, #fff 2px 6px);
                  outline: 1px solid #888; }}
#panel {{ flex: 1 1 380px; min-width: 380px; max-width: 760px; }}
#panel table {{ border-collapse: collapse; }}
#panel td, #panel th {{ padding: 2px 8px; border-bottom: 1px solid #ddd; text-align: left; }}
#histograms img {{ max-width: 480px; margin-right: 12px; }}
img.preview {{ max-width: 720px; width: 100%; }}
</style></head>
<body>
<h1>{title}</h1>
<p>{legend}</p>
<main><svg id="grid" role="img" aria-label="viewpoint grid"></svg>
<section id="panel"><p>Click a viewpoint to open it.</p></section></main>
<h2>Distributions</h2><div id="histograms">{pictures}</div>
<script id="data" type="application/json">{data}</script>
<script>
"use strict";
const viewpoints = JSON.parse(document.getElementById("data").textContent);
const colours = {colours};
const marks = {marks};
const svgNS = "http://www.w3.org/2000/svg";
const rows = 1 + Math.max(...viewpoints.map(v => v.row));
const cols = 1 + Math.max(...viewpoints.map(v => v.col));
const grid = document.getElementById("grid");
const PANEL_PX = 760;  // the panel's widest: its preview is up to 720 px
function cellSize() {{
  // The room the panel leaves beside it (all the width where it wraps below) and the window's height
  // under the grid's top: a small grid large enough to read and click, a large one still on the screen.
  const room = document.querySelector("main").clientWidth;
  const width = room - PANEL_PX - 24 >= 240 ? room - PANEL_PX - 24 : room;
  const height = Math.max(240, document.documentElement.clientHeight - grid.getBoundingClientRect().top - 16);
  return Math.max(3, Math.min(160, Math.floor(Math.min(width / cols, height / rows))));
}}
function layout() {{
  const cell = cellSize();
  grid.setAttribute("width", cols * cell);
  grid.setAttribute("height", rows * cell);
  for (const rect of grid.querySelectorAll("rect")) {{
    rect.setAttribute("x", rect.dataset.col * cell);
    rect.setAttribute("y", (rows - 1 - rect.dataset.row) * cell);
    rect.setAttribute("width", cell);
    rect.setAttribute("height", cell);
  }}
}}
function text(tag, content) {{ const e = document.createElement(tag); e.textContent = content; return e; }}
function keyEntry(shape, colour, label) {{
  const entry = text("span", label);
  entry.className = "key";
  const swatch = document.createElement("i");
  swatch.className = shape;
  if (colour) swatch.style.background = colour;
  entry.prepend(swatch);
  return entry;
}}
function open(v, rect) {{
  for (const r of grid.querySelectorAll("rect.chosen")) r.classList.remove("chosen");
  rect.classList.add("chosen");
  const panel = document.getElementById("panel");
  panel.replaceChildren(text("h2", v.id));
  const share = v.fraction === null ? "" : ", occupied " + (100 * v.fraction).toFixed(1) + " %";
  panel.append(text("p", v.state + (v.reason ? ": " + v.reason : "") + share +
                     " (" + v.lat.toFixed(5) + ", " + v.lon.toFixed(5) + ")"));
  if (v.image) {{
    const img = document.createElement("img");
    img.id = "map-image"; img.src = v.image; img.alt = v.id + " with its episodes";
    panel.append(img);
    const key = document.createElement("p");  // the drawing's dots and lines, in its own colours
    key.id = "map-key";
    key.append(keyEntry("dot", marks.start, "start"), keyEntry("dot", marks.goal, "goal"),
               keyEntry("hatched", null, "occupied"));
    for (const e of v.episodes || []) key.append(keyEntry("line", e.colour, e.id));
    panel.append(key);
  }}
  if (v.episodes) {{
    const table = document.createElement("table");
    const head = table.insertRow();
    for (const h of ["episode", "split", "A* path (m)", "straight (m)"]) head.append(text("th", h));
    for (const e of v.episodes) {{
      const row = table.insertRow();
      const cells = [e.id, e.split, e.length_m.toFixed(1), e.straight_m.toFixed(1)];
      for (const c of cells) row.append(text("td", c));
    }}
    panel.append(table);
  }}
  if (v.preview) {{
    const link = document.createElement("a");
    link.href = v.preview;
    const preview = document.createElement("img");
    preview.id = "preview-image"; preview.src = v.preview; preview.className = "preview";
    preview.alt = v.id + ": snapshot, classes and occupancy";
    link.append(preview);
    panel.append(text("h3", "Preview (snapshot, classes, occupancy)"), link);
  }}
}}
for (const v of viewpoints) {{
  const rect = document.createElementNS(svgNS, "rect");
  rect.setAttribute("fill", colours[v.state]);
  rect.dataset.id = v.id;
  rect.dataset.row = v.row;
  rect.dataset.col = v.col;
  const title = document.createElementNS(svgNS, "title");
  title.textContent = v.id + ": " + v.state + (v.reason ? " (" + v.reason + ")" : "") +
    (v.fraction === null ? "" : ", occupied " + (100 * v.fraction).toFixed(1) + " %");
  rect.append(title);
  rect.addEventListener("click", () => open(v, rect));
  grid.append(rect);
}}
layout();
window.addEventListener("resize", layout);
</script>
</body></html>
"""
