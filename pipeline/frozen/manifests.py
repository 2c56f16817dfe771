"""The frozen dataset's two manifests, checked on open, so that nothing reads shards or splits that were
changed, damaged or drawn from other data.

``shards/manifest.json`` lists every shard (file, table, rows, bytes, sha256) with the counts, the recipe's
settings and the schema version; :func:`read_manifest` checks every field that is read, each file's size,
row count (Parquet metadata) and place inside the folder, and with ``verify`` its sha256.
``splits/splits.json`` beside a splits table names the shards it was drawn from (each folder's manifest
sha256), its settings and counts, and :func:`splits_hash` of its labels; :func:`read_splits` refuses a table
that does not match it, with the command that draws it again.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.base import environment
from pipeline.base.atomic import file_sha256
from pipeline.base.errors import DatasetError
from pipeline.base.tables import typed_value

SCHEMA_VERSION = 1
"""Of the shards (their Parquet schemas) and their manifest."""
MANIFEST = "manifest.json"
SPLITS_FILE = "splits.parquet"
SPLITS = ("train", "val", "test", "unseen", "reserved")
SPLITS_SCHEMA_VERSION = 1
"""Of a splits table's manifest (``splits.json``)."""
TABLES = ("maps", "episodes")


def read_manifest(directory: Path, verify: bool = True) -> dict:
    """A dataset's manifest, checked: every field that is read has its type, every shard lies inside
    ``directory`` with the size and row count (Parquet metadata) the manifest gives, and the counts are
    the shards' rows; with ``verify``, every shard's sha256 too."""
    path = directory / MANIFEST
    rebuild = f"rebuild the shards: python -m pipeline run {directory.parent.name} --force shards"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: no readable manifest ({exc}); {_what_to_do(directory)}") from exc
    _check_object(manifest, path, rebuild)
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema version {manifest.get('schema_version')}, expected {SCHEMA_VERSION}"
        )
    _field(manifest, "city", str, path, rebuild)
    _field(manifest, "settings", dict, path, rebuild)
    counts = _field(manifest, "counts", dict, path, rebuild)
    rows = {table: 0 for table in TABLES}
    seen: set[str] = set()
    for n, shard in enumerate(_field(manifest, "shards", list, path, rebuild)):
        where = f"shards[{n}]."
        _check_object(shard, path, rebuild, f"shards[{n}]")
        name = _field(shard, "file", str, path, rebuild, where)
        if name in seen:
            raise DatasetError(f"{path}: [{where}file] {name!r} is listed twice; {rebuild}")
        seen.add(name)
        table = _field(shard, "table", str, path, rebuild, where)
        if table not in TABLES:
            raise DatasetError(f"{path}: [{where}table] {table!r}; expected {' or '.join(TABLES)}")
        for key in ("rows", "bytes"):
            if _field(shard, key, int, path, rebuild, where) < 0:
                raise DatasetError(f"{path}: [{where}{key}] {shard[key]} is negative")
        _field(shard, "sha256", str, path, rebuild, where)
        file = _inside(directory, name, path, where)
        _check_shard(file, shard, verify, rebuild)
        rows[table] += shard["rows"]
    for table in TABLES:
        if _field(counts, table, int, path, rebuild, "counts.") != rows[table]:
            raise DatasetError(
                f"{path}: [counts.{table}] {counts[table]}, but its shards hold {rows[table]} rows; "
                f"the manifest was modified or damaged: {rebuild}"
            )
    return manifest


def manifest_sha256(directory: Path) -> str:
    """The sha256 of a shards folder's manifest (which holds every shard's): the identity of the shards
    that a splits table was drawn from."""
    return file_sha256(directory / MANIFEST)


def _what_to_do(directory: Path) -> str:
    """What a reader given a folder without a manifest most likely meant: the city folder above its
    shards, or a city not built yet."""
    if (directory / "shards" / MANIFEST).is_file():
        return f"this is a city's folder: its dataset is {directory / 'shards'}"
    if directory.name == "shards" and not (directory / MANIFEST).exists():
        city = directory.parent.name
        return (
            f"no dataset is built here: `make dataset CITY={city}` builds it (`python -m pipeline run "
            f"{city}`), and `make train-data` builds the nine training cities and their splits (about 40 min "
            "on 2 cores)"
        )
    return "is this a dataset's shards folder?"


def _check_object(value: Any, path: Path, hint: str, where: str = "") -> None:
    """Refuse a JSON value that is not an object (a dict), naming the file and ``where`` in it."""
    if not isinstance(value, dict):
        at = f"[{where}] is" if where else "is"
        raise DatasetError(f"{path}: {at} a JSON {_json_type(value)}, expected an object; {hint}")


def _json_type(value: Any) -> str:
    return {dict: "object", list: "list", str: "string", bool: "boolean", type(None): "null"}.get(
        type(value), "number"
    )


def _field(obj: dict, key: str, kind: type, path: Path, hint: str, where: str = "") -> Any:
    """``obj[key]``, refused (naming the file and ``where + key``) if missing or not of ``kind``: str, int,
    a dict (JSON object) or a list."""
    if key not in obj:
        raise DatasetError(f"{path}: [{where}{key}] missing; {hint}")
    value = obj[key]
    if kind in (dict, list):
        if not isinstance(value, kind):
            expected = "an object" if kind is dict else "a list"
            raise DatasetError(
                f"{path}: [{where}{key}] is a {_json_type(value)}, expected {expected}; {hint}"
            )
        return value
    return typed_value(
        value,
        kind,
        str(path),
        where + key,
        lambda at, name, message: DatasetError(f"{at}: [{name}] {message}"),
    )


def _inside(directory: Path, name: str, path: Path, where: str) -> Path:
    """The shard file ``name`` of the manifest ``path``, refused unless it lies inside ``directory`` (a
    relative name without ``..`` that resolves there, links followed)."""
    relative = Path(name)
    if relative.is_absolute() or ".." in relative.parts or not relative.parts:
        raise DatasetError(
            f"{path}: [{where}file] {name!r} is not a file name inside {directory}; a manifest names its "
            "shards relative to its folder, without '..'"
        )
    file = directory / relative
    if not file.resolve().is_relative_to(directory.resolve()):
        raise DatasetError(
            f"{path}: [{where}file] {name!r} resolves to {file.resolve()}, outside {directory}"
        )
    return file


def _check_shard(file: Path, shard: dict, verify: bool, rebuild: str) -> None:
    """A listed shard is there, with its size, (with ``verify``) its sha256, and its row count."""
    if not file.exists():
        raise DatasetError(f"{file}: listed in the manifest but missing; {rebuild}")
    if file.stat().st_size != shard["bytes"]:
        raise DatasetError(
            f"{file}: {file.stat().st_size} bytes, the manifest says {shard['bytes']}; "
            f"the shard was modified or damaged: {rebuild}"
        )
    if verify and file_sha256(file) != shard["sha256"]:
        raise DatasetError(
            f"{file}: sha256 differs from the manifest; the shard was modified or damaged: {rebuild}"
        )
    try:
        rows = pq.read_metadata(file).num_rows
    except (OSError, pa.ArrowException) as exc:
        raise DatasetError(f"{file}: not a readable Parquet file ({_one_line(exc)}); {rebuild}") from exc
    if rows != shard["rows"]:
        raise DatasetError(f"{file}: {rows} rows, the manifest says {shard['rows']}; {rebuild}")


def splits_hash(split_of: Mapping[str, str]) -> str:
    """sha256 of the labels as sorted ``episode_id<TAB>split`` lines: the identity of a splits table
    whatever wrote its Parquet bytes (those differ between pyarrow versions, the labels do not)."""
    digest = hashlib.sha256()
    for episode_id in sorted(split_of):
        digest.update(f"{episode_id}\t{split_of[episode_id]}\n".encode())
    return digest.hexdigest()


def splits_manifest_path(table: Path) -> Path:
    """Where a splits table's manifest lies: beside it, ``splits.json`` for ``splits.parquet``."""
    return table.with_suffix(".json")


def drawn_from(directory: Path, manifest: dict) -> dict[str, str]:
    """How a splits manifest names one shards folder it was drawn from: its city and manifest sha256."""
    return {"city": manifest["city"], "manifest_sha256": manifest_sha256(directory)}


def redraw_command(table: Path, shard_dirs: Sequence[Path], cities: Sequence[str], settings: Any) -> str:
    """The command that draws ``table`` again over these shards (laid out as ``DATA_DIR/<city>/shards``);
    with the ``settings`` it was drawn with (a dict, if known), the same labels come back."""
    words = ["python -m pipeline"]
    data_dirs = {Path(d).parent.parent for d in shard_dirs}
    laid_out = all(Path(d).parts[-2:] == (city, "shards") for d, city in zip(shard_dirs, cities, strict=True))
    if laid_out and len(data_dirs) == 1 and (data_dir := data_dirs.pop()) != environment.data_dir():
        words.append(f"--data-dir {data_dir}")
    words += ["splits", *cities]
    flags = {"seed": "--seed", "test": "--test", "val": "--val", "train": "--train", "group_by": "--by"}
    if isinstance(settings, dict):
        words += [f"{flag} {settings[key]}" for key, flag in flags.items() if key in settings]
    words.append(f"--out {table.parent}")
    return " ".join(words) + ("" if laid_out else " (with each city's shards in DATA_DIR/<city>/shards)")


def read_splits(
    table: Path, shard_dirs: Sequence[Path], manifests: Sequence[dict], verify: bool = True
) -> tuple[dict[str, str], dict[str, Any]]:
    """A splits table (episode id -> split) and its manifest, refused with the command that redraws it if
    the manifest is missing or malformed, it was drawn from other shards than ``shard_dirs`` (whose
    ``manifests`` are given), the table is unreadable, a label is no split, or the counts,
    :func:`splits_hash` or (with ``verify``) the file's sha256 are not the manifest's."""
    path = splits_manifest_path(table)
    cities = [m["city"] for m in manifests]
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        redraw = redraw_command(table, shard_dirs, cities, _old_settings(table))
        if isinstance(exc, FileNotFoundError):
            raise DatasetError(
                f"{table}: no manifest {path.name} beside it (tables drawn before splits had manifests "
                f"have none); redraw it, which gives the same labels: {redraw}"
            ) from None
        raise DatasetError(
            f"{path}: not a readable splits manifest ({_one_line(exc)}); redraw: {redraw}"
        ) from exc
    settings = manifest.get("settings") if isinstance(manifest, dict) else None
    redraw = redraw_command(table, shard_dirs, cities, settings)
    _check_splits_manifest(manifest, path, f"redraw the splits: {redraw}")
    _check_drawn_from(table, manifest["shards"], shard_dirs, manifests, redraw)
    try:  # a damaged file fails in the reader, or as bytes that are no UTF-8 when decoded
        columns = pq.read_table(table, columns=["episode_id", "split"])
        labels, ids = columns["split"].to_pylist(), columns["episode_id"].to_pylist()
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise DatasetError(
            f"{table}: not a readable splits table ({_one_line(exc)}); redraw it: {redraw}"
        ) from exc
    if None in ids:
        raise DatasetError(f"{table}: {ids.count(None)} episode ids are missing (null); redraw it: {redraw}")
    split_of = dict(zip(ids, labels, strict=True))
    unknown = sorted({str(label) for label in labels if label not in SPLITS})
    if unknown:
        raise DatasetError(
            f"{table}: labels {', '.join(unknown)} are no split (splits are "
            f"{', '.join(SPLITS)}); redraw it: {redraw}"
        )
    changed = f"the table was changed after it was drawn; redraw it: {redraw}"
    if len(split_of) != len(labels):
        raise DatasetError(f"{table}: {len(labels) - len(split_of)} episode ids listed twice; {changed}")
    counts = {split: labels.count(split) for split in SPLITS}
    if counts != manifest["counts"]:
        raise DatasetError(
            f"{table}: {_counts_text(counts)} episodes, {path.name} says "
            f"{_counts_text(manifest['counts'])}; {changed}"
        )
    if splits_hash(split_of) != manifest["splits_sha256"]:
        raise DatasetError(f"{table}: its labels are not those {path.name} hashed; {changed}")
    if verify and file_sha256(table) != manifest["file_sha256"]:
        raise DatasetError(
            f"{table}: sha256 differs from {path.name}'s; the file was modified or damaged; "
            f"redraw it: {redraw}"
        )
    return split_of, manifest


def _check_splits_manifest(manifest: Any, path: Path, hint: str) -> None:
    """Every field of a splits manifest that is read, with its type."""
    _check_object(manifest, path, hint)
    if manifest.get("schema_version") != SPLITS_SCHEMA_VERSION:
        raise DatasetError(
            f"{path}: schema version {manifest.get('schema_version')!r}, expected "
            f"{SPLITS_SCHEMA_VERSION}; {hint}"
        )
    for key, kind in (("splits_sha256", str), ("file_sha256", str), ("settings", dict)):
        _field(manifest, key, kind, path, hint)
    counts = _field(manifest, "counts", dict, path, hint)
    counts.setdefault("unseen", 0)  # tables drawn before held-out cities count none
    for split in SPLITS:
        _field(counts, split, int, path, hint, "counts.")
    for n, source in enumerate(_field(manifest, "shards", list, path, hint)):
        _check_object(source, path, hint, f"shards[{n}]")
        for key in ("city", "manifest_sha256"):
            _field(source, key, str, path, hint, f"shards[{n}].")


def _check_drawn_from(
    table: Path, sources: list[dict], shard_dirs: Sequence[Path], manifests: Sequence[dict], redraw: str
) -> None:
    """Refuse a splits table drawn from other shards than those opened, naming the ones that differ."""
    opened = {manifest_sha256(d): f"{d} ({m['city']})" for d, m in zip(shard_dirs, manifests, strict=True)}
    drawn = {s["manifest_sha256"]: s["city"] for s in sources}
    if set(opened) == set(drawn):
        return
    gone = [f"{city} {sha[:12]}…" for sha, city in drawn.items() if sha not in opened] or ["nothing else"]
    new = [f"{name} {sha[:12]}…" for sha, name in opened.items() if sha not in drawn] or ["nothing else"]
    raise DatasetError(
        f"{table}: drawn from other shards (manifest sha256) than those opened: drawn from "
        f"{', '.join(gone)}; opened {', '.join(new)}; open its own shards, or redraw it over these: {redraw}"
    )


def _one_line(exc: BaseException) -> str:
    """An exception's message on one line (Parquet's readers spread theirs over several)."""
    return " ".join(str(exc).split())


def _counts_text(counts: Mapping[str, int]) -> str:
    return ", ".join(f"{split} {counts.get(split)}" for split in SPLITS)


def _old_settings(table: Path) -> Any:
    """The settings of a table drawn before splits had manifests, from the ``counts.json`` then written
    beside it; None if there is none."""
    try:
        return json.loads((table.parent / "counts.json").read_text()).get("settings")
    except (OSError, ValueError, AttributeError):
        return None
