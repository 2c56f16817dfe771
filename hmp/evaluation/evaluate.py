"""Split-wise evaluation: every policy on the same episodes and crowds, in parallel, resumable chunk by
chunk, one output folder per set of settings. Seeds, chunks and multi-crowd trials: ``docs/evaluation.md``.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from hmp.config_files import with_defaults
from hmp.data import DataSpec
from hmp.errors import EvaluationError
from hmp.sim.config import SimConfig, task_of
from hmp.sim.controllers import PolicySource
from hmp.sim.env import CrowdNavEnv
from hmp.sim.lockstep import run_lockstep, shared_policy
from hmp.sim.rollout import LETTERS, EpisodeResult, run_episode
from pipeline.base.atomic import atomic_path, exclusive, write_json
from pipeline.base.backends import Backend, parallel, session
from pipeline.frozen.dataset import Dataset

POLICY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
"""A policy's name, which names its records' folder and file: letters, digits, ``-`` and ``_``, so that no
name reaches outside ``OUT/records`` (``..``, ``a/b``, an empty name)."""

CHUNK_EPISODES = 8
"""Episodes per work item: small enough to lose little to a kill, large enough to amortise set-up."""


def episode_seed(episode_id: str, seed: int, crowd: int = 0) -> int:
    """The seed of an episode's ``crowd``-th crowd: the same for every policy, different for every episode
    and crowd."""
    key = f"{seed}:{episode_id}" + (f":{crowd}" if crowd else "")
    digest = hashlib.sha256(key.encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def select_episodes(dataset: Dataset, split: str | None, episodes: int | None, seed: int) -> list[str]:
    """The split's episodes, or ``episodes`` of them drawn with ``seed`` (the same for every policy)."""
    if episodes is not None and episodes < 1:
        raise EvaluationError(f"episodes {episodes}: must be at least 1")
    ids = dataset.episode_ids(split)
    if not ids:
        raise EvaluationError(f"split {split!r} has no episodes")
    if episodes is not None and episodes < len(ids):
        chosen = np.random.default_rng(seed).choice(len(ids), size=episodes, replace=False)
        ids = [ids[i] for i in sorted(chosen)]
    return ids


def run_chunk(
    data: DataSpec,
    config: SimConfig,
    policy: PolicySource,
    episode_ids: Sequence[str],
    seed: int,
    crowd: int = 0,
    lanes: int = 1,
) -> list[EpisodeResult]:
    """One work item: a fresh env and policy run each episode against its ``crowd``-th crowd; a greedy
    network runs up to ``lanes`` episodes in lockstep (:mod:`hmp.sim.lockstep`), with the same
    results."""
    dataset = data.open()
    actor, config = policy.make(), policy.observing(config)
    shared = shared_policy(actor) if lanes > 1 and len(episode_ids) > 1 else None
    if shared is None:
        env = CrowdNavEnv(dataset, config)
        return [run_episode(env, actor, e, episode_seed(e, seed, crowd)) for e in episode_ids]
    greedy, batched = shared
    envs = [CrowdNavEnv(dataset, config) for _ in range(min(lanes, len(episode_ids)))]
    return run_lockstep(
        lambda env, e: run_episode(env, greedy, e, episode_seed(e, seed, crowd)), episode_ids, envs, batched
    )


SCHEMA = pa.schema(
    [
        ("episode_id", pa.string()),
        ("policy", pa.string()),
        ("crowd", pa.int32()),
        ("outcome", pa.string()),
        ("hit", pa.string()),
        ("time_s", pa.float64()),
        ("steps", pa.int32()),
        ("path_length_m", pa.float64()),
        *[(f"min_gap_{e}_m", pa.float64()) for e in LETTERS],
        *[(f"danger_{e}_m", pa.list_(pa.float64())) for e in LETTERS[:-1]],
    ]
)
"""Per-episode records, one row per (policy, episode, crowd)."""


def to_table(policy: str, results: Sequence[EpisodeResult], crowd: int = 0) -> pa.Table:
    columns: dict[str, list] = {
        "episode_id": [r.episode_id for r in results],
        "policy": [policy] * len(results),
        "crowd": [crowd] * len(results),
        "outcome": [r.outcome for r in results],
        "hit": [r.hit for r in results],
        "time_s": [r.elapsed_s for r in results],
        "steps": [r.steps for r in results],
        "path_length_m": [r.path_length_m for r in results],
    }
    columns |= {f"min_gap_{e}_m": [r.min_gap_m[e] for r in results] for e in LETTERS}
    columns |= {f"danger_{e}_m": [list(r.danger_m[e]) for r in results] for e in LETTERS[:-1]}
    return pa.table(columns, schema=SCHEMA)


def from_table(table: pa.Table) -> list[EpisodeResult]:
    rows = table.to_pylist()
    return [
        EpisodeResult(
            r["episode_id"],
            r["outcome"],
            r["hit"],
            r["time_s"],
            r["steps"],
            r["path_length_m"],
            {e: r[f"min_gap_{e}_m"] for e in LETTERS},
            {e: tuple(r[f"danger_{e}_m"]) for e in LETTERS[:-1]},
        )
        for r in rows
    ]


def chunks_of(dataset: Dataset, episode_ids: Sequence[str]) -> list[tuple[str, ...]]:
    """Episodes grouped by map (ids are ``city/map/pair``), each map's split into chunks."""
    by_map: dict[str, list[str]] = {}
    for episode_id in episode_ids:
        by_map.setdefault(episode_id.rsplit("/", 1)[0], []).append(episode_id)
    return [
        tuple(ids[i : i + CHUNK_EPISODES])
        for ids in by_map.values()
        for i in range(0, len(ids), CHUNK_EPISODES)
    ]


def check_policy_name(name: str) -> str:
    """``name`` if it may name a policy's records (:data:`POLICY_NAME`), else one line saying why not."""
    if not POLICY_NAME.fullmatch(name):
        raise EvaluationError(
            f"policy name {name!r}: use 1-64 letters, digits, '-' or '_', starting with a letter or digit "
            "(it names the policy's records folder), e.g. hmp-drl=reports/models/hmp-drl.pt"
        )
    return name


def records_folder(out: Path, policy: str) -> Path:
    """The folder of a policy's loose chunk records, always a child of ``out/records``."""
    return out / "records" / check_policy_name(policy)


def chunk_file(out: Path, policy: str, chunk: Sequence[str], crowd: int = 0) -> Path:
    """Where a work item's records are written as it finishes (until :func:`pack` gathers them)."""
    key = hashlib.sha256("\n".join(chunk).encode()).hexdigest()[:16]
    return records_folder(out, policy) / f"{key}-crowd{crowd}.parquet"


def packed_file(out: Path, policy: str) -> Path:
    """A policy's records gathered into one file, with the ``chunk`` (file stem) each row came from."""
    return out / "records" / f"{check_policy_name(policy)}.parquet"


def _record_tables(out: Path, policy: str) -> tuple[pa.Table | None, dict[str, Path]]:
    """The packed table, if any, and the chunk files not already in it (a kill between packing and
    removing the chunk files leaves both)."""
    packed_path = packed_file(out, policy)
    packed = pq.read_table(packed_path) if packed_path.exists() else None
    held = set(packed.column("chunk").to_pylist()) if packed is not None else set()
    folder = records_folder(out, policy)
    files = {f.stem: f for f in sorted(folder.glob("*.parquet"))} if folder.exists() else {}
    return packed, {stem: f for stem, f in files.items() if stem not in held}


def done_chunks(out: Path, policy: str) -> set[str]:
    """The chunk stems (:func:`chunk_file`'s) whose records ``out`` holds for ``policy``."""
    packed, loose = _record_tables(out, policy)
    return set(loose) | (set(packed.column("chunk").to_pylist()) if packed is not None else set())


def pack(out: Path, policy: str) -> None:
    """Gather a policy's chunk files into its packed file (atomically, rows by chunk), then remove them: a
    1 000-episode evaluation is one small file per policy, not hundreds, and can be committed."""
    packed, loose = _record_tables(out, policy)
    if not loose:
        return
    tables = [] if packed is None else [packed]
    for stem, file in loose.items():
        table = pq.read_table(file)
        tables.append(table.append_column("chunk", pa.array([stem] * len(table), pa.string())))
    whole = pa.concat_tables(tables).sort_by("chunk")  # stable: a chunk's rows keep their order
    with atomic_path(packed_file(out, policy)) as tmp:
        pq.write_table(whole, tmp, compression="zstd")
    shutil.rmtree(records_folder(out, policy))


def settings_of(
    dataset: Dataset, split: str | None, ids: Sequence[str], config: SimConfig, seed: int
) -> dict:
    """What makes records comparable, as plain JSON values (the dataset by its manifests' hashes and its
    splits' hash)."""
    manifests = sorted(
        hashlib.sha256(json.dumps(m, sort_keys=True).encode()).hexdigest() for m in dataset.manifests
    )
    settings = {
        "manifests": manifests,
        "splits_sha256": dataset.splits_hash,
        "split": split,
        "episodes": list(ids),
        "config": config.task,
        "seed": seed,
    }
    return json.loads(json.dumps(settings))


def settings_config(held: dict) -> dict:
    """A recorded evaluation config as one written now would be: settings added since at their defaults,
    and without the training part (which older records held at its defaults), the checkpoint view or the
    scoring reward (:func:`~hmp.sim.config.task_of`)."""
    defaults = SimConfig().simulation
    return task_of({k: v for k, v in with_defaults(held, defaults).items() if k in defaults})


def claim_output(out: Path, settings: dict) -> None:
    """Record the settings in ``out``, or refuse if it holds records of other settings."""
    path = out / "evaluation.json"
    if not path.exists():
        write_json(path, settings)
        return
    held = json.loads(path.read_text())
    held["config"] = settings_config(held.get("config", {}))
    if "splits_sha256" not in held and settings["splits_sha256"] is not None:
        raise EvaluationError(
            f"{path} holds no splits hash (recorded before evaluations kept one), so its records cannot be "
            "checked against these splits: use another --out or delete it, or if they were made with these "
            f'splits, add "splits_sha256": "{settings["splits_sha256"]}" to it'
        )
    differing = sorted(k for k in settings.keys() | held.keys() if held.get(k) != settings.get(k))
    if differing:
        raise EvaluationError(
            f"{out} holds an evaluation with other settings ({', '.join(differing)}); "
            "use another --out folder or delete it"
        )


def claim_policies(out: Path, policies: Sequence[PolicySource], replace_stale: bool) -> None:
    """Record what made each policy's records in ``out`` (``policies.json``), or refuse records of the same
    name made by another identity (other weights): with ``replace_stale``, drop them to be made again."""
    path = out / "policies.json"
    held = json.loads(path.read_text()) if path.exists() else {}
    for policy in policies:
        identity = policy.identity
        records, packed = records_folder(out, policy.name), packed_file(out, policy.name)
        if held.get(policy.name, identity) != identity and (records.exists() or packed.exists()):
            if not replace_stale:
                raise EvaluationError(
                    f"{out} holds records of {policy.name} made by other weights ({held[policy.name][:12]}…, "
                    f"now {identity[:12]}…); use another --out or delete {packed} and {records}"
                )
            shutil.rmtree(records, ignore_errors=True)
            packed.unlink(missing_ok=True)
        held[policy.name] = identity
    write_json(path, held)


def evaluate(
    data: DataSpec,
    policies: Sequence[PolicySource],
    out: Path,
    config: SimConfig = SimConfig(),  # noqa: B008 - frozen, so one shared default is safe
    split: str | None = "test",
    episodes: int | None = None,
    seed: int = 0,
    backend: Backend | None = None,
    progress: bool = True,
    crowds: int = 1,
    replace_stale: bool = False,
    lanes: int = 1,
) -> dict[str, list[EpisodeResult]]:
    """Run every policy on the same episodes and ``crowds`` crowds each (resuming what ``out`` already
    holds); results by policy, one per (episode, crowd). Records of a policy name made by other weights
    are refused, or with ``replace_stale`` made again. ``lanes``: episodes a worker runs in lockstep
    (work items then gather maps' chunks to hold that many; the records are the same)."""
    names = checked_policies(policies, config, crowds)
    backend = backend or Backend()  # HMP_BACKEND as it is now, not at import
    dataset = data.open()
    ids = select_episodes(dataset, split, episodes, seed)
    with exclusive(out, "hmp evaluate"):  # one writer per folder
        claim_output(out, settings_of(dataset, split, ids, config, seed))
        claim_policies(out, policies, replace_stale)
        todo = work_items(out, policies, chunks_of(dataset, ids), crowds, lanes)
        total = len(policies) * len(ids) * crowds
        bar = tqdm(total=total, desc="evaluate", unit="episode", disable=not progress)
        bar.update(total - sum(len(c) for _, group, _ in todo for c in group))
        try:
            with session(backend):
                run_work_items(out, data, config, todo, seed, lanes, backend, bar)
        finally:  # also when interrupted: what was run is kept packed
            bar.close()
            for name in names:
                pack(out, name)
        return load_results(out, names, crowds)


def checked_policies(policies: Sequence[PolicySource], config: SimConfig, crowds: int) -> list[str]:
    """The policies' names, once each, every saved model opened and checked against ``config`` (its step,
    :meth:`~hmp.sim.controllers.PolicySource.observing`) before anything is run or written."""
    names = [check_policy_name(p.name) for p in policies]
    if len(set(names)) != len(names):
        raise EvaluationError(f"policy names must differ, got {', '.join(names)}")
    if crowds < 1:
        raise EvaluationError(f"need at least one crowd per episode, got {crowds}")
    for policy in policies:
        policy.observing(config)
    return names


WorkItem = tuple[PolicySource, list[tuple[str, ...]], int]
"""A policy, the chunks it runs together (:func:`gathered`) and against which crowd."""


def work_items(
    out: Path, policies: Sequence[PolicySource], chunks: Sequence[tuple[str, ...]], crowds: int, lanes: int
) -> list[WorkItem]:
    """What is still to run: each policy's chunks whose records ``out`` lacks, crowd by crowd, gathered to
    hold ``lanes`` episodes."""
    done = {p.name: done_chunks(out, p.name) for p in policies}
    return [
        (p, group, crowd)
        for crowd in range(crowds)
        for p in policies
        for group in gathered(
            [c for c in chunks if chunk_file(out, p.name, c, crowd).stem not in done[p.name]], lanes
        )
    ]


def run_work_items(
    out: Path,
    data: DataSpec,
    config: SimConfig,
    todo: Sequence[WorkItem],
    seed: int,
    lanes: int,
    backend: Backend,
    bar: tqdm,
) -> None:
    """Run ``todo`` on the backend's workers, each chunk's records written as its work item finishes."""
    runner = parallel(backend, len(todo))
    jobs: Iterator[tuple[Any, tuple[Any, ...], dict[str, Any]]] = (
        (_run_and_label, (data, config, p, group, seed, crowd, lanes), {}) for p, group, crowd in todo
    )
    for policy, group, crowd, results in runner(jobs):
        for chunk, chunk_results in zip(group, results, strict=True):
            with atomic_path(chunk_file(out, policy.name, chunk, crowd)) as tmp:
                pq.write_table(to_table(policy.name, chunk_results, crowd), tmp)
            bar.update(len(chunk))


def gathered(chunks: Sequence[tuple[str, ...]], episodes: int) -> list[list[tuple[str, ...]]]:
    """Consecutive chunks gathered into work items of at least ``episodes`` episodes (the last may hold
    fewer); one chunk each for 1."""
    groups: list[list[tuple[str, ...]]] = []
    for chunk in chunks:
        if not groups or sum(len(c) for c in groups[-1]) >= episodes:
            groups.append([])
        groups[-1].append(chunk)
    return groups


def _run_and_label(
    data: DataSpec,
    config: SimConfig,
    policy: PolicySource,
    group: list[tuple[str, ...]],
    seed: int,
    crowd: int,
    lanes: int,
) -> tuple[PolicySource, list[tuple[str, ...]], int, list[list[EpisodeResult]]]:
    """A work item's chunks run together; their results split back by chunk."""
    results = iter(run_chunk(data, config, policy, [e for chunk in group for e in chunk], seed, crowd, lanes))
    return policy, group, crowd, [[next(results) for _ in chunk] for chunk in group]


def load_results(
    out: Path, policies: Sequence[str], crowds: int | None = 1
) -> dict[str, list[EpisodeResult]]:
    """The records in ``out`` of the named policies and the first ``crowds`` crowds (None: all there are),
    in episode order (then crowd order)."""
    results = {}
    for name in policies:
        packed, loose = _record_tables(out, name)
        tables = [] if packed is None else [packed.drop_columns("chunk")]
        tables += [pq.read_table(f) for f in loose.values()]
        table = pa.concat_tables(tables) if tables else SCHEMA.empty_table()
        crowd = table.column("crowd").to_pylist()
        rows = [(r, c) for r, c in zip(from_table(table), crowd, strict=True) if crowds is None or c < crowds]
        results[name] = [r for r, _ in sorted(rows, key=lambda rc: (rc[0].episode_id, rc[1]))]
    return results
