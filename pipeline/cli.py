"""Command line of the dataset pipeline: ``python -m pipeline run CITY``, ``status CITY`` and the tools.

:data:`DESCRIPTION` is what ``--help`` prints (plain text: argparse shows docstrings as they are written).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from pipeline.base import environment
from pipeline.base.arguments import parse
from pipeline.base.atomic import exclusive
from pipeline.base.backends import BACKENDS, Backend
from pipeline.base.errors import PipelineError, SettingsError
from pipeline.base.images import read_png, write_png
from pipeline.base.tables import InvalidSetting
from pipeline.frozen.manifests import SPLITS_FILE
from pipeline.jobs.runner import Pipeline, StageReport
from pipeline.jobs.stage import StageContext
from pipeline.recipe import load_recipe
from pipeline.recipe.settings import EMBEDDED, ClassifySettings, OccupancySettings
from pipeline.semantics.colour_table import palette_lut
from pipeline.semantics.palette import DEFAULT_PALETTE, PALETTES, SemanticClass, get_palette
from pipeline.stages import all_stages
from pipeline.stages.card import BROWSER, step_counts, write_card
from pipeline.stages.classify import classify_image
from pipeline.stages.previews import class_colour_image, write_map_preview, write_preview
from pipeline.stages.shards import ShardsStage
from pipeline.stages.splits import SplitsStage, make_splits
from pipeline.tileserver.extracts import resolve_extract, with_extract_region
from pipeline.tools.export import export_movingai
from pipeline.tools.joint import write_joint_card
from pipeline.tools.plan import plan_city, plan_text

Subcommands = argparse._SubParsersAction
"""What ``add_subparsers`` returns (argparse names no public type for it)."""


def _count_or_fraction(value: str) -> int | float:
    """``1000`` is a count of episodes, ``0.8`` and ``1.0`` are fractions: as in a recipe's TOML."""
    try:
        number: int | float = int(value) if value.strip().isdigit() else float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{value}: a count (1000) or a fraction (0.8)") from exc
    if number < 0:
        raise argparse.ArgumentTypeError(f"{value}: must not be negative")
    return number


def _stage_list(value: str) -> list[str]:
    return [s.strip() for s in value.split(",") if s.strip()]


DESCRIPTION = """\
Build navigation datasets from OpenStreetMap tiles: a recipe under datasets/ (or a .toml path) names a
region; `run` lays viewpoints over it, fetches and classifies tiles, makes occupancy maps, start-goal pairs
and Parquet shards, and resumes where a killed run stopped.

examples:
  python -m pipeline run helsinki                 # build (or resume) data/helsinki/
  python -m pipeline status helsinki              # done / failed / pending per stage
  python -m pipeline preview helsinki r0004c0001  # one map's snapshot, classes and occupancy
  python -m pipeline splits helsinki kotka --test 100 --val 50 --train 1.0
"""


CITY = "a recipe name under datasets/ (helsinki) or a path to a .toml recipe"
"""A city argument's help."""


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m pipeline`` argument parser: the shared ``--data-dir`` and one subcommand each."""
    parser = argparse.ArgumentParser(
        prog="python -m pipeline",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--data-dir", type=Path, default=environment.data_dir(), help="outputs go to DATA_DIR/<city>/"
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for add in (_add_run, _add_status, _add_preview, _add_card, _add_classify, _add_splits, _add_plan,
                _add_export, _add_classes):  # fmt: skip
        add(commands)
    return parser


def _add_run(commands: Subcommands) -> None:
    """``run CITY``: build or resume a city's stages."""
    stage_names = ", ".join(s.name for s in all_stages())
    run = commands.add_parser("run", help="run (or resume) a city's stages")
    run.add_argument("city", help=CITY)
    run.add_argument("--stages", type=_stage_list, help=f"comma-separated subset of: {stage_names}")
    run.add_argument(
        "--force", type=_stage_list, default=[], metavar="STAGE", help="redo STAGE and the stages after it"
    )
    run.add_argument("--jobs", type=int, default=0, help="parallel workers (default: all cores)")
    run.add_argument(
        "--backend", choices=BACKENDS, default=environment.backend_name(), help="loky (this machine) or dask"
    )
    run.add_argument(
        "--scheduler",
        default=environment.scheduler(),
        help="Dask scheduler address (tcp://host:port); default: a local cluster of --jobs workers",
    )
    run.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_status(commands: Subcommands) -> None:
    """``status CITY``: the ledger's counts."""
    status = commands.add_parser("status", help="per-stage done / failed / pending counts")
    status.add_argument("city", help=CITY)


def _add_preview(commands: Subcommands) -> None:
    """``preview CITY [MAP_ID]``: one map's pictures, or a contact sheet."""
    preview = commands.add_parser(
        "preview",
        help="write a map's preview (snapshot | classes | occupancy), or without MAP_ID a contact sheet",
    )
    preview.add_argument("city", help=CITY)
    preview.add_argument("map_id", nargs="?", help="a viewpoint id such as r0002c0001")
    preview.add_argument(
        "--out", type=Path, default=None, help="contact sheet: default DATA_DIR/<city>/preview.png"
    )
    preview.add_argument(
        "--cell-px", type=int, default=256, help="side of each snapshot in the contact sheet"
    )


def _add_card(commands: Subcommands) -> None:
    """``card CITY``: the dataset card (and browser) again."""
    card = commands.add_parser(
        "card",
        help="rewrite a built city's dataset card (shards/README.md), and with --html its dataset browser",
    )
    card.add_argument("city", help=CITY)
    card.add_argument(
        "--html", action="store_true", help="also the browser: DATA_DIR/<city>/browser/index.html (offline)"
    )


def _add_classify(commands: Subcommands) -> None:
    """``classify IMAGE OUT``: one carto render into classes."""
    classify = commands.add_parser(
        "classify",
        help="classify one map image into a class-id PNG and a coloured picture of the classes",
        description="Classify every pixel of a carto render into the 15 classes. OUT gets the class ids "
        "(0-14, in the order `classes` prints) as an 8-bit greyscale PNG of the input's size in pixels, "
        "which looks black to people since the ids are small; OUT's stem + '-colour.png' (or --colour) gets "
        "the same classes in the previews' display colours.",
    )
    classify.add_argument("image", type=Path, help="a carto render (PNG)")
    classify.add_argument("out", type=Path, help="the class-id PNG to write")
    classify.add_argument(
        "--colour", type=Path, default=None, help="the coloured PNG to write (default: OUT-colour.png)"
    )
    classify.add_argument("--palette", default=DEFAULT_PALETTE, choices=sorted(PALETTES))
    classify.add_argument("--max-colour-distance", type=int, default=ClassifySettings.max_colour_distance)


def _add_splits(commands: Subcommands) -> None:
    """``splits CITY...``: train/val/test (and unseen) over built shards."""
    splits = commands.add_parser(
        "splits",
        help="redraw train/val/test splits over one or more cities' shards (the shards are only read)",
    )
    splits.add_argument("cities", nargs="+", help="recipe names or paths; their shards must exist")
    splits.add_argument("--seed", type=int, default=None, help="default: the first recipe's [splits] seed")
    for name in ("train", "val", "test"):
        splits.add_argument(
            f"--{name}",
            type=_count_or_fraction,
            default=None,
            help="a count (1000) or a fraction (0.8) of what the counts leave",
        )
    splits.add_argument("--by", choices=("map", "episode"), default=None, help="deal whole maps or episodes")
    splits.add_argument(
        "--stratify", choices=("none", "city"), default=None, help="city: deal each city's maps on its own"
    )
    splits.add_argument(
        "--max-city-share",
        type=float,
        default=None,
        help="with --stratify city: most of test or val one city holds",
    )
    splits.add_argument(
        "--hold-out",
        nargs="+",
        default=None,
        metavar="CITY",
        help="cities labelled 'unseen' whole, in no other split",
    )
    splits.add_argument(
        "--leave-out",
        nargs="+",
        default=None,
        metavar="CITY",
        help="cities whose train and val episodes are set aside (reserved) after the deal, their test kept: "
        "the same table for a leave-one-city-out measurement",
    )
    splits.add_argument(
        "--fresh-from",
        type=Path,
        default=None,
        metavar="TABLE",
        help="a retired splits table (of the same shards): no map of its test split goes to this one's test",
    )
    splits.add_argument(
        "--out",
        type=Path,
        default=None,
        help="the folder of the table, its manifest (splits.json), its counts and (several cities) its card; "
        "default DATA_DIR/<name>/splits/, <name> the city or the cities joined by '+'",
    )


def _add_plan(commands: Subcommands) -> None:
    """``plan CITY``: a region's cost before it runs."""
    plan = commands.add_parser("plan", help="count maps and tiles of a region and project storage and time")
    plan.add_argument("city", help=CITY)
    plan.add_argument("--measured", default="helsinki", help="a city with a finished run to take costs from")
    plan.add_argument("--workers", default="1,2,16,64", help="worker counts to project for (comma-separated)")


def _add_export(commands: Subcommands) -> None:
    """``export movingai CITY OUT``: the dataset in another tool's format."""
    export = commands.add_parser("export", help="write a city's dataset in another tool's format")
    formats = export.add_subparsers(dest="format", required=True)
    movingai = formats.add_parser(
        "movingai",
        help="MovingAI .map and .scen files, for grid-pathfinding benchmarks",
        description="Each map as a MovingAI .map (octile; '.' free, '@' occupied) and its episodes as a "
        ".scen with their optimal lengths, on the grid the episodes were planned on (obstacles inflated by "
        "the robot's footprint) or, with --raw, the occupancy as it is. The move rule is in OUT/README.md.",
    )
    movingai.add_argument(
        "city", help="a recipe name or path whose dataset is built (DATA_DIR/<city>/shards)"
    )
    movingai.add_argument("out", type=Path, help="the folder to write")
    movingai.add_argument(
        "--raw", action="store_true", help="the occupancy without the footprint's inflation"
    )
    movingai.add_argument("--no-progress", action="store_true")


def _add_classes(commands: Subcommands) -> None:
    """``classes``: the palette as JSON."""
    classes = commands.add_parser("classes", help="print the palette's classes and colours as JSON")
    classes.add_argument("--palette", default=DEFAULT_PALETTE, choices=sorted(PALETTES))


def _print_reports(reports: list[StageReport]) -> int:
    failed = 0
    for r in reports:
        print(f"{r.stage:>10}: {r.completed} done now, {r.skipped} already done, {len(r.failed)} failed")
        for failure in r.failed[:10]:
            print(f"{'':>12}{failure.item}: {failure.reason} (attempt {failure.attempts})")
        if len(r.failed) > 10:
            print(f"{'':>12}... and {len(r.failed) - 10} more (python -m pipeline status)")
        failed += len(r.failed)
    if failed:
        print(f"{failed} item(s) failed; run again to retry them.", file=sys.stderr)
    return 1 if failed else 0


def _what_there_is(city_dir: Path) -> list[str]:
    """The end of a run: what the dataset holds, how many viewpoints were dropped and why (the card's
    :func:`~pipeline.stages.card.step_counts`), and where its files are; nothing before its shards."""
    shards = city_dir / ShardsStage.name
    try:
        counts = step_counts(city_dir)
    except PipelineError:
        return []
    found = [f"{city_dir.name}: {counts['maps']} maps, {counts['episodes']} episodes in {shards}"]
    under, unpaired = counts["below the minimum occupancy"], counts["without a valid pair"]
    if under or unpaired:
        why = f"{under} viewpoint(s) under the occupancy minimum, {unpaired} map(s) without a valid pair"
        found.append(f"{'dropped':>10}: {why}")
    places = {
        "card": shards / "README.md",
        "splits": city_dir / "splits" / SPLITS_FILE,
        "browser": city_dir / BROWSER,
    }
    found += [f"{name:>10}: {path}" for name, path in places.items() if path.exists()]
    return found


def palette_classes(palette_name: str) -> list[dict[str, object]]:
    """Each class of a palette: id, name (for people and recipes), key (in data), reference colours, and
    whether recipes default it to occupied."""
    palette = get_palette(palette_name)
    occupied = OccupancySettings().occupied
    return [
        {
            "id": int(c),
            "name": c.label,
            "key": c.key,
            "colours": sorted(set(palette.colours_of(c, exact_only=True))),
            "occupied_by_default": c.label in occupied,
        }
        for c in SemanticClass
    ]


def _classify_one(
    image_path: Path, out: Path, colour: Path | None, palette_name: str, max_colour_distance: int
) -> int:
    result = classify_image(
        read_png(image_path, colour=True), palette_lut(get_palette(palette_name), max_colour_distance)
    )
    colour = colour or out.with_name(f"{out.stem}-colour.png")
    write_png(out, result.classes)
    write_png(colour, class_colour_image(result.classes))
    written = {"image": str(image_path), "out": str(out), "colour": str(colour), "palette": palette_name}
    print(json.dumps({**written, **result.report()}))
    return 0


def _redraw_splits(args: argparse.Namespace) -> int:
    recipes = [load_recipe(city) for city in args.cities]
    overrides: dict[str, Any] = {
        k: v
        for k, v in (
            ("seed", args.seed),
            ("train", args.train),
            ("val", args.val),
            ("test", args.test),
            ("group_by", args.by),
            ("stratify", args.stratify),
            ("max_city_share", args.max_city_share),
            ("hold_out", tuple(args.hold_out) if args.hold_out is not None else None),
            ("leave_out", tuple(args.leave_out) if args.leave_out is not None else None),
        )
        if v is not None
    }
    try:
        settings = dataclasses.replace(recipes[0].splits, **overrides)
    except InvalidSetting as exc:
        raise SettingsError("command line", exc.key, exc.message) from exc
    except ValueError as exc:
        raise SettingsError("command line", "splits", str(exc)) from exc
    names = [r.name for r in recipes]
    out = args.out or (
        args.data_dir / "+".join(names) / SplitsStage.name  # one rule: data/<name>/splits/, a+b for several
    )
    shard_dirs = [args.data_dir / name / "shards" for name in names]
    cities = [args.data_dir / name for name in names]
    with ExitStack() as locks:  # the cities it reads and the folder it writes, as a run of them would
        inside = any(out.is_relative_to(c) for c in cities)
        for folder in [*(c for c in cities if c.exists()), *([] if inside else [out])]:  # none made here
            locks.enter_context(exclusive(folder, "pipeline splits"))
        manifest = make_splits(shard_dirs, settings, out / SPLITS_FILE, args.fresh_from)
        report: dict[str, object] = {
            "splits": str(out / SPLITS_FILE),
            "episodes": manifest["counts"],
            "splits_sha256": manifest["splits_sha256"],
        }
        if len(names) == 1 and args.out is None:  # the city's own splits: its card shows them at once
            city = with_extract_region(recipes[0])
            report["card"] = str(write_card(StageContext(city, args.data_dir / names[0]), browser=True)[0])
        if len(names) > 1:
            report["card"] = str(write_joint_card(cities, out / SPLITS_FILE, dataclasses.asdict(settings)))
    print(json.dumps(report))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit status."""
    args = parse(build_parser(), argv)
    try:
        if args.command == "classify":
            return _classify_one(args.image, args.out, args.colour, args.palette, args.max_colour_distance)
        if args.command == "classes":
            print(json.dumps(palette_classes(args.palette), indent=1))
            return 0
        if args.command == "splits":
            return _redraw_splits(args)
        if args.command == "export":
            given = Path(args.city)
            is_folder = (given / "manifest.json").is_file()
            shards = given if is_folder else args.data_dir / load_recipe(args.city).name / ShardsStage.name
            written = export_movingai(shards, args.out, raw=args.raw, progress=not args.no_progress)
            print(f"{(len(written) - 1) // 2} maps written to {args.out} ({args.out / 'README.md'})")
            return 0
        if args.command == "plan":
            workers = [int(n) for n in args.workers.split(",")]
            print(plan_text(plan_city(args.city, args.measured, args.data_dir), workers))
            return 0
        recipe = with_extract_region(load_recipe(args.city))
        if recipe.tiles.source == EMBEDDED:
            resolve_extract(recipe)  # a missing, foreign or too small extract stops here, before any work
        pipeline = Pipeline(recipe, all_stages(), args.data_dir)
        if args.command == "run":
            backend = Backend(args.backend, args.scheduler, args.jobs)
            reports = pipeline.run(args.stages, args.force, progress=not args.no_progress, backend=backend)
            code = _print_reports(reports)
            print(*_what_there_is(pipeline.city_dir), sep="\n")
            return code
        if args.command == "card":
            for path in write_card(StageContext(recipe, pipeline.city_dir), browser=args.html)[:1]:
                print(path)
            if args.html:
                print(pipeline.city_dir / "browser" / "index.html")
            return 0
        if args.command == "preview":
            if args.map_id:
                print(write_map_preview(StageContext(recipe, pipeline.city_dir), args.map_id))
            else:
                print(write_preview(pipeline.city_dir, args.out, args.cell_px))
            return 0
        print(f"{'stage':>10}  {'done':>6}  {'failed':>6}  {'pending':>7}")
        for s in pipeline.status():
            pending = "?" if s.pending is None else str(s.pending)
            print(f"{s.stage:>10}  {s.done:>6}  {len(s.failed):>6}  {pending:>7}")
            for failure in s.failed[:10]:
                print(f"{'':>12}{failure.item}: {failure.reason}")
        return 0
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
