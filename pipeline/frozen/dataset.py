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

import itertools
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.base.errors import DatasetError
from pipeline.frozen.manifests import SPLITS, read_manifest, read_splits
from pipeline.semantics.palette import SemanticClass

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


def city_of(episode_id: str) -> str:
    """The city (the recipe's name) of an episode id, which reads ``<city>/<map>/<index>``, or of a map id
    (``<city>/<map>``)."""
    return episode_id.split("/", 1)[0]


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
        self,
        shard_dirs: Sequence[str | Path],
        splits: str | Path | None = None,
        verify: bool = True,
        sealed: Sequence[str] = (),
    ):
        self.sealed = tuple(sealed)
        """Splits whose episodes this dataset refuses to list or read (``make reproduce`` seals the test
        splits while it trains and selects, so that no decision can see them)."""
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
        if split in self.sealed:
            raise self._sealed(split)
        if split is not None and not self.split_of:
            raise DatasetError(
                f"split {split!r} needs a splits table, and this dataset was opened without one "
                "(Dataset(..., splits=PATH), or --splits PATH on the command line)"
            )
        sealed = set(self.sealed)
        return sorted(
            e
            for e in self._episodes
            if (split is None or self.split_of.get(e) == split) and self.split_of.get(e) not in sealed
        )

    def _sealed(self, split: str) -> DatasetError:
        return DatasetError(
            f"the {split} split is sealed here: it is read only after every network is frozen (trained and "
            "selected on val), never while one is trained or chosen"
        )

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
        if self.split_of.get(episode_id) in self.sealed:
            raise self._sealed(self.split_of[episode_id])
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


def _index_ids(path: Path, key: str, index: dict[str, _Location]) -> None:
    shard = _Shard.of(path)
    for group in range(_parquet(shard).num_row_groups):
        ids = _read(shard, group, [key])[key].to_pylist()
        for row, item in enumerate(ids):
            index[item] = _Location(shard, group, row)


@lru_cache(maxsize=64)
def _parquet(shard: _Shard) -> pq.ParquetFile:
    return pq.ParquetFile(shard.path)


_READING = threading.Lock()
"""One read at a time: the cached ``ParquetFile`` readers are shared by every thread of a process (lockstep
episodes), and concurrent reads of one reader corrupt its read cache (``ArrowInvalid: ReadRangeCache did not
find matching cache entry``, or a crash)."""


def _read(shard: _Shard, group: int, columns: list[str] | None = None) -> pa.Table:
    with _READING:
        return _parquet(shard).read_row_group(group, columns=columns)


@lru_cache(maxsize=8)
def _row_group(shard: _Shard, group: int) -> pa.Table:
    return _read(shard, group)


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
