"""The frozen dataset: Parquet schema, occupancy-grid encoding, and the reader that ``hmp`` uses.

A dataset directory (``data/<city>/shards/``) holds ``maps-NNNNN.parquet`` and ``episodes-NNNNN.parquet``
shards and a ``manifest.json`` with the schema version, counts, settings and a sha256 per shard, checked
on open (fields and types, row counts against the files' Parquet metadata, every file inside the folder).
Splits live beside it in ``data/<name>/splits/splits.parquet`` (episode id -> split; ``<name>`` is the city,
or the cities joined by ``+`` for a table over several), so they can be redrawn without touching the
shards; ``splits.json`` beside the table is its manifest (the shards it was drawn from, settings, counts
and :func:`splits_hash`), so a table changed, damaged or drawn from other shards is refused on open.

Coordinates: cells are ``(row, col)`` of the occupancy grid, row 0 at the north edge. Metric coordinates are
in the map frame: origin at the map's south-west corner, x east, y north, a cell's centre at
``x = (col + 0.5) * resolution_m``, ``y = (height - row - 0.5) * resolution_m``.

Occupancy grids are stored per map as ``zstd(np.packbits(occupied))`` (row-major, True = occupied) in a
column that Parquet does not compress again, with small row groups: reading one map decompresses ~10 kB,
not a whole row group of grids.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import environment
from pipeline.errors import DatasetError
from pipeline.jobs.atomic import file_sha256
from pipeline.jobs.tables import typed_value
from pipeline.semantics.palette import SemanticClass

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
SPLITS_FILE = "splits.parquet"
SPLITS = ("train", "val", "test", "reserved")
SPLITS_SCHEMA_VERSION = 1
"""Of a splits table's manifest (``splits.json``)."""
TABLES = ("maps", "episodes")
_ZSTD = pa.Codec("zstd")

CLASS_SHARES = pa.struct([(c.key, pa.float64()) for c in SemanticClass])

MAPS_SCHEMA = pa.schema(
    [
        ("map_id", pa.string()),
        ("city", pa.string()),
        ("center_lat", pa.float64()),
        ("center_lon", pa.float64()),
        ("bbox_west", pa.float64()),
        ("bbox_south", pa.float64()),
        ("bbox_east", pa.float64()),
        ("bbox_north", pa.float64()),
        ("zoom", pa.int8()),
        ("resolution_m", pa.float64()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("occupancy_fraction", pa.float64()),
        ("class_shares", CLASS_SHARES),
        ("grid", pa.binary()),
    ]
)
CELL = pa.list_(pa.int32(), 2)
EPISODES_SCHEMA = pa.schema(
    [
        ("episode_id", pa.string()),
        ("map_id", pa.string()),
        ("city", pa.string()),
        ("start_row", pa.int32()),
        ("start_col", pa.int32()),
        ("goal_row", pa.int32()),
        ("goal_col", pa.int32()),
        ("start_x_m", pa.float64()),
        ("start_y_m", pa.float64()),
        ("goal_x_m", pa.float64()),
        ("goal_y_m", pa.float64()),
        ("path", pa.list_(CELL)),
        ("path_length_m", pa.float64()),
        ("euclidean_m", pa.float64()),
    ]
)
SPLITS_SCHEMA = pa.schema([("episode_id", pa.string()), ("map_id", pa.string()), ("split", pa.string())])


def encode_grid(occupied: np.ndarray) -> bytes:
    """Bit-pack and zstd-compress a boolean occupancy grid."""
    return _ZSTD.compress(np.packbits(occupied.astype(bool), axis=None), asbytes=True)


def decode_grid(blob: bytes, height: int, width: int) -> np.ndarray:
    """The boolean grid (True = occupied) back from :func:`encode_grid`."""
    n = height * width
    packed = _ZSTD.decompress(blob, decompressed_size=(n + 7) // 8, asbytes=True)
    return np.unpackbits(np.frombuffer(packed, np.uint8), count=n).view(bool).reshape(height, width)


Cells = TypeVar("Cells", float, np.ndarray)
"""A cell index or an array of them."""


def cell_to_metres(row: Cells, col: Cells, height: int, resolution_m: float) -> tuple[Cells, Cells]:
    """A cell centre in the map frame (x east, y north, origin at the south-west corner); cells one by one
    or as arrays."""
    return (col + 0.5) * resolution_m, (height - row - 0.5) * resolution_m


@dataclass(frozen=True)
class MapRecord:
    """One map of the dataset."""

    map_id: str
    city: str
    resolution_m: float
    occupied: np.ndarray
    """``(height, width)`` bool, True = occupied."""
    occupancy_fraction: float
    center_lat: float
    center_lon: float


@dataclass(frozen=True)
class EpisodeRecord:
    """One navigation episode: its map, start, goal and the optimal A* path."""

    episode_id: str
    split: str | None
    map: MapRecord
    start: tuple[int, int]
    goal: tuple[int, int]
    path: np.ndarray
    """``(n, 2)`` int32 cells, start first."""
    path_length_m: float
    euclidean_m: float


@dataclass(frozen=True)
class _Shard:
    """A shard file as it was when indexed: a rewritten file is another shard, so caches never mix them."""

    path: Path
    mtime_ns: int
    size: int

    @classmethod
    def of(cls, path: Path) -> _Shard:
        stat = path.stat()
        return cls(path, stat.st_mtime_ns, stat.st_size)


@dataclass(frozen=True)
class _Location:
    shard: _Shard
    row_group: int
    row: int


class Dataset:
    """Frozen shards of one or more cities, with optional splits; verified on open.

    >>> ds = Dataset(["data/helsinki/shards"], splits="data/helsinki/splits/splits.parquet")
    >>> for episode in ds.episodes("train"): ...
    >>> ds.episode("helsinki/r0001c0002/0").map.occupied.shape
    """

    def __init__(
        self, shard_dirs: Sequence[str | Path], splits: str | Path | None = None, verify: bool = True
    ):
        self.manifests = [read_manifest(Path(d), verify=verify) for d in shard_dirs]
        self.shard_dirs = tuple(Path(d) for d in shard_dirs)
        self.splits_path = None if splits is None else Path(splits)
        self._episodes: dict[str, _Location] = {}
        self._maps: dict[str, _Location] = {}
        for directory, manifest in zip(self.shard_dirs, self.manifests, strict=True):
            for shard in manifest["shards"]:
                path = directory / shard["file"]
                index = self._episodes if shard["table"] == "episodes" else self._maps
                key = "episode_id" if shard["table"] == "episodes" else "map_id"
                _index_ids(path, key, index)
        self.split_of: dict[str, str] = {}
        self.splits_manifest: dict[str, Any] | None = None
        """The splits table's manifest (``splits.json``), as checked on open; None without splits."""
        if self.splits_path is not None:
            self.split_of, self.splits_manifest = read_splits(
                self.splits_path, self.shard_dirs, self.manifests, verify
            )
            unknown = set(self.split_of) - set(self._episodes)
            if unknown:
                raise DatasetError(
                    f"{splits}: {len(unknown)} episode ids are in no shard, e.g. {min(unknown)}"
                )

    @property
    def splits_hash(self) -> str | None:
        """The splits' :func:`splits_hash` (checked against their manifest on open), None without splits:
        what runs and evaluations record, so that they never resume or compare across other splits."""
        return None if self.splits_manifest is None else self.splits_manifest["splits_sha256"]

    def __len__(self) -> int:
        return len(self._episodes)

    def episode_ids(self, split: str | None = None) -> list[str]:
        """Episode ids, sorted; of one split if given."""
        if split is not None and split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; splits are {', '.join(SPLITS)}")
        if split is not None and not self.split_of:
            raise DatasetError(
                f"split {split!r} needs a splits table, and this dataset was opened without one "
                "(Dataset(..., splits=PATH), or --splits PATH on the command line)"
            )
        return sorted(e for e in self._episodes if split is None or self.split_of.get(e) == split)

    def episodes(self, split: str | None = None) -> Iterator[EpisodeRecord]:
        """Every episode (of a split), grouped by shard and row group so each is read once."""
        ids = self.episode_ids(split)
        where = self._episodes
        ids.sort(key=lambda e: (str(where[e].shard.path), where[e].row_group, where[e].row))
        for episode_id in ids:
            yield self.episode(episode_id)

    def episodes_by_map(self, split: str | None = None) -> Iterator[list[EpisodeRecord]]:
        """:meth:`episodes` a map at a time (the shards keep a map's episodes together): for work over every
        map, with one decoded map in memory at once."""
        for _, group in itertools.groupby(self.episodes(split), key=lambda e: e.map.map_id):
            yield list(group)

    def episode_table(self, columns: Sequence[str]) -> pa.Table:
        """``columns`` of every episode as one table, no map decoded: for summaries over a whole dataset,
        whose maps (4 MB each decoded) would not fit in memory together."""
        tables = [
            pq.read_table(directory / shard["file"], columns=list(columns))
            for directory, manifest in zip(self.shard_dirs, self.manifests, strict=True)
            for shard in manifest["shards"]
            if shard["table"] == "episodes"
        ]
        return pa.concat_tables(tables)

    def episode(self, episode_id: str) -> EpisodeRecord:
        """One episode by id, reading one row group of one shard."""
        location = self._episodes.get(episode_id)
        if location is None:
            raise DatasetError(f"no episode {episode_id!r} in this dataset")
        group = _row_group(location.shard, location.row_group)
        row = group.drop_columns(["path"]).slice(location.row, 1).to_pylist()[0]
        # The path as one numpy view of the list's values, not 2 000 Python lists.
        path = group["path"].combine_chunks()[location.row].values.flatten().to_numpy()
        return EpisodeRecord(
            episode_id=episode_id,
            split=self.split_of.get(episode_id),
            map=self.map(row["map_id"]),
            start=(row["start_row"], row["start_col"]),
            goal=(row["goal_row"], row["goal_col"]),
            path=path.reshape(-1, 2).astype(np.int32, copy=False),
            path_length_m=row["path_length_m"],
            euclidean_m=row["euclidean_m"],
        )

    def map(self, map_id: str) -> MapRecord:
        """One map by id, its grid decoded."""
        location = self._maps.get(map_id)
        if location is None:
            raise DatasetError(f"no map {map_id!r} in this dataset")
        return _map_record(location)


def read_manifest(directory: Path, verify: bool = True) -> dict:
    """A dataset's manifest, checked: every field that is read has its type, every shard lies inside
    ``directory`` with the size and row count (Parquet metadata) the manifest gives, and the counts are
    the shards' rows; with ``verify``, every shard's sha256 too."""
    path = directory / MANIFEST
    rebuild = f"rebuild the shards: python -m pipeline run {directory.parent.name} --force shards"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(
            f"{path}: no readable manifest ({exc}); is this a dataset's shards folder?"
        ) from exc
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
        raise DatasetError(f"{file}: {file.stat().st_size} bytes, the manifest says {shard['bytes']}; "
                           f"the shard was modified or damaged: {rebuild}")  # fmt: skip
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


# -- splits -------------------------------------------------------------------------------------------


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
        raise DatasetError(f"{table}: labels {', '.join(unknown)} are no split (splits are "
                           f"{', '.join(SPLITS)}); redraw it: {redraw}")  # fmt: skip
    changed = f"the table was changed after it was drawn; redraw it: {redraw}"
    if len(split_of) != len(labels):
        raise DatasetError(f"{table}: {len(labels) - len(split_of)} episode ids listed twice; {changed}")
    counts = {split: labels.count(split) for split in SPLITS}
    if counts != manifest["counts"]:
        raise DatasetError(f"{table}: {_counts_text(counts)} episodes, {path.name} says "
                           f"{_counts_text(manifest['counts'])}; {changed}")  # fmt: skip
    if splits_hash(split_of) != manifest["splits_sha256"]:
        raise DatasetError(f"{table}: its labels are not those {path.name} hashed; {changed}")
    if verify and file_sha256(table) != manifest["file_sha256"]:
        raise DatasetError(f"{table}: sha256 differs from {path.name}'s; the file was modified or damaged; "
                           f"redraw it: {redraw}")  # fmt: skip
    return split_of, manifest


def _check_splits_manifest(manifest: Any, path: Path, hint: str) -> None:
    """Every field of a splits manifest that is read, with its type."""
    _check_object(manifest, path, hint)
    if manifest.get("schema_version") != SPLITS_SCHEMA_VERSION:
        raise DatasetError(f"{path}: schema version {manifest.get('schema_version')!r}, expected "
                           f"{SPLITS_SCHEMA_VERSION}; {hint}")  # fmt: skip
    for key, kind in (("splits_sha256", str), ("file_sha256", str), ("settings", dict)):
        _field(manifest, key, kind, path, hint)
    counts = _field(manifest, "counts", dict, path, hint)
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


def _index_ids(path: Path, key: str, index: dict[str, _Location]) -> None:
    shard = _Shard.of(path)
    parquet = _parquet(shard)
    for group in range(parquet.num_row_groups):
        ids = parquet.read_row_group(group, columns=[key])[key].to_pylist()
        for row, item in enumerate(ids):
            index[item] = _Location(shard, group, row)


@lru_cache(maxsize=64)
def _parquet(shard: _Shard) -> pq.ParquetFile:
    return pq.ParquetFile(shard.path)


@lru_cache(maxsize=8)
def _row_group(shard: _Shard, group: int) -> pa.Table:
    return _parquet(shard).read_row_group(group)


@lru_cache(maxsize=16)
def _map_record(location: _Location) -> MapRecord:
    row = _row_group(location.shard, location.row_group).slice(location.row, 1).to_pylist()[0]
    return MapRecord(
        map_id=row["map_id"],
        city=row["city"],
        resolution_m=row["resolution_m"],
        occupied=decode_grid(row["grid"], row["height"], row["width"]),
        occupancy_fraction=row["occupancy_fraction"],
        center_lat=row["center_lat"],
        center_lon=row["center_lon"],
    )
