"""``make reproduce``: the report's tables from scratch, with one training protocol.

Trains SARL, EB-CADRL and HMP-DRL with the protocol's config and HMP-DRL once more with the ablation's
overlay over it (R_cp = 0); diagnoses each network after imitation and at its kept weights; evaluates
the kept weights on the test split with 12 agents per spawn (Tables 1 and 3), on the unseen cities, and
on the test split with 3 (Table 2); and
writes into the report folder the tables and bar charts (``reproduced/``), each run's curves, the kept
weights with where they came from (``models/``), and the part of ``README.md`` between
:data:`BEGIN` and :data:`END`. Every step resumes: training and evaluation continue their folders, and a
diagnosis already written is read back, so a killed ``make reproduce`` is simply run again. A network
shipped in ``models/`` with its config and dataset is not trained again: a machine without the runs (a
fresh clone) evaluates the shipped weights, and networks trained on several machines (``only``) meet there.
The test evaluations live in ``reproduced/test-<N>-agents/`` with their records packed one file per policy,
so that they are committed with the report and a later machine resumes them too.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

from hmp.config_files import with_defaults
from hmp.data import SEALED, DataSpec
from hmp.errors import TrainError
from hmp.evaluation.evaluate import evaluate
from hmp.evaluation.metrics import (
    ROW_LABELS,
    TABLE_ROWS,
    Metrics,
    paired,
    per_city_table,
    score_gap,
    summarise,
    table_cell,
)
from hmp.evaluation.paper import PAPER_TEST_EPISODES, paper_value
from hmp.evaluation.report import write_report
from hmp.learning.config import HmpConfig, load_config
from hmp.learning.diagnose import Diagnosis, diagnose, read_diagnosis
from hmp.learning.failures import Failure, cause_table, draw, failures, worst
from hmp.learning.model import preset
from hmp.learning.runs import SAME_DATA, dataset_record, model_file
from hmp.learning.saved import TrainedPolicy, saved_identity
from hmp.learning.train import train
from hmp.sim.config import with_agents_per_spawn, without_view
from hmp.sim.controllers import Baseline, PolicySource
from hmp.sim.rollout import EpisodeResult
from pipeline.base.atomic import write_bytes, write_json
from pipeline.base.backends import Backend
from pipeline.frozen.dataset import city_of
from pipeline.frozen.manifests import SPLITS_FILE
from pipeline.frozen.splits_tables import leave_city_out

BEGIN, END = "<!-- make reproduce: begin -->", "<!-- make reproduce: end -->"
"""The markers of the generated part of the report's README; the rest is the authors'."""
ABLATION = "hmp-drl-no-r-cp"
"""The ablation's column: HMP-DRL trained without the checkpoint reward."""
ABLATION_OVERLAY = "ablations/no-checkpoint-reward"
"""The ablation's overlay over the protocol: ``[reward] checkpoint = 0`` (``configs/ablations/``)."""
FAITHFUL = {"sarl": "baselines/sarl", "eb-cadrl": "baselines/eb-cadrl"}
"""The paper's baselines as their own papers define them: each its overlay of reward, state and teacher
over the protocol (``configs/baselines/``)."""
PATH_INFORMED = {"sarl-path": "sarl", "eb-cadrl-path": "eb-cadrl"}
"""Extra rows: SARL's and EB-CADRL's networks trained with HMP-DRL's reward and path-following teacher
(the baselines shipped before 2026-12-24), which ask whether a global-path reward alone closes the gap."""
LEFT_OUT = "hmp-drl-loco-"
"""A leave-one-city-out network's name before its city: ``hmp-drl-loco-london`` is HMP-DRL trained with
the protocol on the splits with London's train and val episodes set aside (``reserved``), and measured on
them, against the ORCA robot and the shipped HMP-DRL that trained on them."""
BASELINES = ("orca", "orca-goal", "path")
LOCO_AGENTS = 12
"""Agents per spawn of the leave-one-city-out tables (as the unseen-city test's)."""
ABLATION_AGENTS = 12
"""The ablation is evaluated in the scenarios with this many agents per spawn (the paper's Table 3)."""
COMPARED = (
    ("hmp-drl", "sarl"),
    ("hmp-drl", "eb-cadrl"),
    ("eb-cadrl", "sarl"),
    ("hmp-drl", ABLATION),
    ("sarl-path", "sarl"),
    ("eb-cadrl-path", "eb-cadrl"),
    ("hmp-drl", "orca"),
)
"""The pairs compared trial by trial in every scenario (a pair whose policies a scenario lacks is left out,
as the ablation is at 3 agents): the paper's WS order HMP-DRL > EB-CADRL > SARL, HMP-DRL's SR against
SARL's and against the ablation's, what the path's reward and teacher give each baseline, and HMP-DRL
against the ORCA robot it imitates (the bar a learned planner has to clear)."""
MIN_TRIALS = {"test": 1000, "unseen": 300, "reserved": 300}
"""Trials per table: a split with fewer episodes runs each against as many crowds as it takes."""


@dataclass(frozen=True)
class Network:
    """One trained network of the tables: its column name, config and run folder."""

    name: str
    config: HmpConfig
    run: Path
    left_out: str | None = None
    """The city whose train and val episodes the network trains without (leave one city out)."""

    def data(self, data: DataSpec) -> DataSpec:
        """What the network trains and is measured on: ``data``, or for a left-out city ``data``'s splits
        with the city's train and val ``reserved``
        (:func:`~pipeline.frozen.splits_tables.leave_city_out`, written beside the run folders)."""
        if self.left_out is None:
            return data
        if data.splits is None:
            raise TrainError(f"{self.name} leaves a city out of a splits table: give the splits")
        table = self.run.with_name(f"splits-without-{self.left_out}") / SPLITS_FILE
        leave_city_out(data.splits, data.shards, self.left_out, table)
        return replace(data, splits=table)

    @property
    def kept(self) -> Path:
        return self.run / "best.pt"

    @property
    def imitated(self) -> Path:
        return model_file(self.run, "il", 0)

    def kept_as(self) -> str:
        """Which validated checkpoint the kept weights are (``model-rl-0000400``), by content."""
        kept = self.kept.read_bytes()
        saved = sorted((self.run / "checkpoints").glob("model-*.pt"))
        return next((p.stem for p in saved if p.read_bytes() == kept), "best.pt")


def networks(
    protocol: str | Path, ablation: str | Path, runs: Path, leave_out: Sequence[str] = ()
) -> list[Network]:
    """The networks of the tables: the faithful SARL and EB-CADRL, HMP-DRL, the ablation (HMP-DRL with the
    ``ablation`` overlay over the protocol), the path-informed pair and HMP-DRL without each city of
    ``leave_out`` (checked against the data by :func:`reproduce`), each in ``runs/<protocol>-<name>``;
    refuses an ablation overlay that changes more than R_cp to 0."""
    config, without = load_config(protocol), load_config(protocol, ablation)
    if without.reward.checkpoint != 0:
        raise TrainError(f"the ablation {ablation} must set [reward] checkpoint = 0")
    if replace(without, reward=replace(without.reward, checkpoint=config.reward.checkpoint)) != config:
        raise TrainError(f"the ablation {ablation} must set [reward] checkpoint = 0 and nothing else")

    def variant(c: HmpConfig, v: str) -> HmpConfig:
        return replace(c, train=replace(c.train, variant=v))

    def run(name: str) -> Path:
        return runs / f"{Path(protocol).stem}-{name}"

    faithful = [
        Network(name, load_config(protocol, overlay), run(name)) for name, overlay in FAITHFUL.items()
    ]
    informed = [Network(name, variant(config, v), run(name)) for name, v in PATH_INFORMED.items()]
    ours = [
        Network("hmp-drl", variant(config, "hmp-drl"), run("hmp-drl")),
        Network(ABLATION, variant(without, "hmp-drl"), run(ABLATION)),
    ]
    loco = [Network(LEFT_OUT + c, variant(config, "hmp-drl"), run(LEFT_OUT + c), c) for c in leave_out]
    return [*faithful, *ours, *informed, *loco]


def diagnosed(
    data: DataSpec, net: Network, checkpoint: Path, episodes: int, backend: Backend, progress: bool
) -> Diagnosis:
    """The diagnosis of one of ``net``'s checkpoints on the val split, kept beside it."""
    path = net.run / f"diagnosis-{checkpoint.stem}-val{episodes}.json"
    if path.exists():
        return read_diagnosis(path)
    return diagnose(data, net.config, checkpoint, path, split="val", episodes=episodes, backend=backend,
                    progress=progress)  # fmt: skip


class Scenario(NamedTuple):
    """A table: its name (the split it reads, or ``loco-<city>`` for a left-out city's) and agents per spawn;
    equal to the plain ``(name, agents)`` tuple, so tables are looked up by either."""

    name: str
    agents: int

    @classmethod
    def without(cls, city: str) -> Scenario:
        """The leave-one-city-out table of ``city``: its reserved episodes, :data:`LOCO_AGENTS` per spawn."""
        return cls(f"loco-{city}", LOCO_AGENTS)

    @property
    def left_out(self) -> str | None:
        """The city the table's network never saw, for a leave-one-city-out table."""
        return self.name.removeprefix("loco-") if self.name.startswith("loco-") else None

    @property
    def network(self) -> str | None:
        """The network trained without the table's city (:data:`LEFT_OUT` and the city)."""
        return LEFT_OUT + self.left_out if self.left_out else None

    @property
    def split(self) -> str:
        """The split the table reads."""
        return "reserved" if self.left_out else self.name

    @property
    def explained(self) -> bool:
        """Whether its failures are replayed and drawn: the tables of cities a network never saw."""
        return self.name == "unseen" or self.left_out is not None


SCENARIOS = (Scenario("test", 12), Scenario("unseen", 12), Scenario("test", 3))
"""The tables' splits and agents per spawn, in the order they are evaluated and reported: Tables 1 and 3,
the unseen-city test (a user's first question: does the planner work on my city?), then Table 2."""


def reproduce(
    data: DataSpec,
    protocol: str | Path,
    ablation: str | Path,
    runs: Path,
    report: Path,
    backend: Backend,
    episodes: int | None = None,
    crowds: int | None = None,
    diagnosis_episodes: int = 40,
    progress: bool = True,
    only: Sequence[str] | None = None,
    leave_out: Sequence[str] = (),
) -> dict[Scenario, dict[str, Metrics]] | None:
    """Train, diagnose and ship every network not yet shipped, with the test splits sealed; then evaluate
    (``episodes`` of each split, all by default, × ``crowds``: by default as many as :data:`MIN_TRIALS`
    asks of the whole split, one for a sample) and write the report; the tables by scenario. With
    ``only``, just those networks are trained and shipped, and nothing is evaluated (None): several
    processes can so train side by side, and a later machine take up the shipped weights. Each city of
    ``leave_out`` adds HMP-DRL trained without its train and val episodes, and its table on them."""
    cities = sorted({city_of(e) for e in data.open().episode_ids()})
    strange = sorted(set(leave_out) - set(cities))
    if strange:
        raise TrainError(f"cannot leave out {', '.join(strange)}: the data's cities are {', '.join(cities)}")
    nets = networks(protocol, ablation, runs, leave_out)
    names = [n.name for n in nets]
    unknown = sorted(set(only or ()) - set(names))
    if unknown:
        raise TrainError(f"unknown network {', '.join(unknown)}: the networks are {', '.join(names)}")
    specs = {n.name: n.data(data) for n in nets}  # each left-out table drawn before any work
    chosen = [n for n in nets if only is None or n.name in only]
    about = trained_and_shipped(chosen, specs, report / "models", backend, diagnosis_episodes, progress)
    if only is not None:
        return None
    if len(about) < len(nets):  # only if models/ changed under this process
        raise TrainError(
            f"{report / 'models'} lost the weights of {', '.join(sorted(set(names) - set(about)))}"
        )
    # Every network is frozen now: the sealed splits are read, once, by the shipped weights.
    task, held = load_config(protocol), data.open()
    tables: dict[Scenario, dict[str, Metrics]] = {}
    outcomes: dict[Scenario, dict[str, list[EpisodeResult]]] = {}

    def table(spec: DataSpec, learned: list[Network], scenario: Scenario, ids: int, what: str) -> None:
        """One scenario's evaluation (its records committed under ``reproduced/``) and its table."""
        split, agents = scenario.split, scenario.agents
        folder = report / "reproduced" / scenario_folder(*scenario, episodes, crowds)
        trials = crowds or (1 if episodes else math.ceil(MIN_TRIALS[split] / ids))
        results = evaluated(spec, learned, report / "models", with_agents_per_spawn(task, agents), folder,
                            split, episodes, trials, backend, progress)  # fmt: skip
        tables[scenario], outcomes[scenario] = {k: summarise(r) for k, r in results.items()}, results
        count = len(next(iter(results.values())))
        write_report(tables[scenario], folder, f"{what}, {count} trials, {agents} agents per spawn", results)

    for scenario in SCENARIOS:
        split_ids = held.episode_ids(scenario.split)
        if not split_ids:
            continue  # splits drawn without held-out cities have no unseen-city table
        learned = [
            n
            for n in nets
            if n.left_out is None and (scenario.agents == ABLATION_AGENTS or n.name != ABLATION)
        ]
        table(data, learned, scenario, len(split_ids), f"{scenario.split} split")
    ours = next(n for n in nets if n.name == "hmp-drl")
    for net, city in ((n, n.left_out) for n in nets if n.left_out is not None):
        # The city's train and val episodes, which the shipped HMP-DRL trained on and this network never saw.
        spec = specs[net.name]
        reserved = len(spec.open().episode_ids("reserved"))
        table(spec, [ours, net], Scenario.without(city), reserved, f"{city} left out")
    folders = {s: scenario_folder(*s, episodes, crowds) for s in tables}
    why = {
        scenario: explained(specs, task, report, folders[scenario], scenario, outcomes[scenario], backend)
        for scenario in tables
        if scenario.explained
    }
    section = report_section(nets, about, tables, outcomes, protocol, ablation, data, folders, why)
    write_section(report / "README.md", section)
    return tables


def trained_and_shipped(
    nets: Sequence[Network],
    specs: dict[str, DataSpec],
    models: Path,
    backend: Backend,
    diagnosis_episodes: int,
    progress: bool,
) -> dict[str, dict]:
    """Each network's shipped JSON, training, diagnosing and shipping first those not yet shipped for their
    config and data (``specs``, by name); with the test splits sealed (training, validation and diagnosis
    cannot open them)."""
    about: dict[str, dict] = {}
    for net in nets:
        sealed = replace(specs[net.name], sealed=SEALED)
        dataset = dataset_record(sealed.open())
        if (found := shipped(net, models, dataset)) is not None:
            print(f"{net.name}: shipped in {models} with this config and data; not trained again")
        else:
            train(sealed, net.config, net.run, backend, progress)
            diagnoses = [diagnosed(sealed, net, p, diagnosis_episodes, backend, progress)
                         for p in (net.imitated, net.kept)]  # fmt: skip
            ship(net, models.parent, diagnoses)
            found = shipped(net, models, dataset)
        if found is not None:
            about[net.name] = found
    return about


def evaluated(
    data: DataSpec,
    learned: Sequence[Network],
    models: Path,
    config: HmpConfig,
    folder: Path,
    split: str,
    episodes: int | None,
    trials: int,
    backend: Backend,
    progress: bool,
) -> dict[str, list[EpisodeResult]]:
    """The baselines' and the shipped networks' results on one scenario, trial by trial (resumed from
    ``folder``'s records)."""
    policies: list[PolicySource] = [Baseline(b) for b in BASELINES]
    device = config.train.device
    policies += [TrainedPolicy(n.name, models / f"{n.name}.pt", device) for n in learned]
    return evaluate(data, policies, folder, config, split=split, episodes=episodes, backend=backend,
                    crowds=trials, progress=progress, replace_stale=True,
                    lanes=config.train.envs_per_worker)  # fmt: skip


@dataclass(frozen=True)
class Explained:
    """A table's failures, each replayed and put down to a cause, and the worst of the network that never
    saw the table's city, drawn."""

    found: dict[str, list[Failure]]
    """By network: its failed trials."""
    trials: dict[str, int]
    drawn_by: str
    pictures: list[tuple[Path, Failure]]


def explained(
    specs: dict[str, DataSpec],
    task: HmpConfig,
    report: Path,
    folder: str,
    scenario: Scenario,
    results: dict[str, list[EpisodeResult]],
    backend: Backend,
) -> Explained:
    """The unseen-city or leave-one-city-out table's HMP-DRL failures (and the left-out network's), each
    replayed (kept in ``reproduced/<folder>/failures/``), and the worst five of the network that never saw
    the city drawn into ``reproduced/<folder>/worst/``."""
    left_out = scenario.network
    learned = ["hmp-drl", *([left_out] if left_out else [])]
    spec = specs[left_out or "hmp-drl"]
    where = report / "reproduced" / folder
    config = with_agents_per_spawn(task, scenario.agents)
    seed = json.loads((where / "evaluation.json").read_text())["seed"]
    models, kept = report / "models", where / "failures"
    found = {
        n: failures(spec, config, models / f"{n}.pt", results[n], seed, backend, kept / f"{n}.json")
        for n in learned
    }
    drawn_by = learned[-1]
    chosen = worst(found[drawn_by], results["orca"])
    pictures = draw(spec, config, models / f"{drawn_by}.pt", chosen, seed, where / "worst")
    trials = {n: len(results[n]) for n in learned}
    return Explained(found, trials, drawn_by, list(zip(pictures, chosen, strict=True)))


def scenario_folder(split: str, agents: int, episodes: int | None, crowds: int | None) -> str:
    """``reproduced/``'s folder of one scenario: ``<split>-<N>-agents`` for the whole split with the trials
    :data:`MIN_TRIALS` asks for (the one committed), a name of its own for a sample or other crowds, so that
    they never meet its records."""
    name = f"{split}-{agents}-agents"
    if episodes is not None:
        name += f"-{episodes}-episodes"
    return name + (f"-{crowds}-crowds" if crowds is not None else "")


def shipped(net: Network, models: Path, dataset: dict[str, Any]) -> dict | None:
    """What ``models/<name>.json`` says of the shipped weights, if they are ``net``'s: its config, trained
    on ``dataset`` (a :func:`~hmp.learning.runs.dataset_record`, matched on :data:`SAME_DATA`: a record
    without the splits' hash is of other data); None, saying why, if it was shipped for another config or
    data (to train again). Weights that are not what the JSON ships (another sha256, another variant, or
    a config or dataset recorded in the file that is not the JSON's) are refused in one line."""
    about_file, weights = models / f"{net.name}.json", models / f"{net.name}.pt"
    if not (about_file.exists() and weights.exists()):
        return None
    about = json.loads(about_file.read_text())
    check_identity(weights, about_file, about)
    config = with_defaults(about["config"], HmpConfig().as_json())
    trained_on = about["dataset"]
    if trained_as(config, net) != trained_as(net.config.as_json(), net):
        print(f"{net.name}: {about_file} was shipped for another config than this protocol's; training again")
        return None
    if not all(key in trained_on and trained_on[key] == dataset[key] for key in SAME_DATA):
        print(f"{net.name}: {about_file} was shipped for another dataset or splits; training again")
        return None
    return about


def as_json(value: Any) -> Any:
    """``value`` as JSON gives it back (tuples as lists): how a JSON sidecar holds what a file holds."""
    return json.loads(json.dumps(value))


def check_identity(weights: Path, about_file: Path, about: dict[str, Any]) -> None:
    """Refuse shipped weights that are not what their JSON says: changed bytes, another variant, or (files
    that record them) another config or dataset."""
    sha = hashlib.sha256(weights.read_bytes()).hexdigest()
    if sha != about["sha256"]:
        raise TrainError(
            f"{weights} (sha256 {sha[:12]}…) is not the file {about_file} ships (sha256 "
            f"{about['sha256'][:12]}…): put the shipped file back, or delete both to train it again"
        )
    inside, variant = saved_identity(weights), about["config"]["train"]["variant"]
    found = {"variant": (inside["variant"], variant)}
    if "config" in inside:  # both as the code now reads them: a setting added since takes its default in each
        defaults = HmpConfig().as_json()
        found["config"] = (
            as_json(with_defaults(inside["config"], defaults)),
            with_defaults(about["config"], defaults),
        )
    if "dataset" in inside:
        held, shipped_on = inside["dataset"], about["dataset"]
        found["dataset"] = ({k: held.get(k) for k in SAME_DATA}, {k: shipped_on.get(k) for k in SAME_DATA})
    differing = [key for key, (a, b) in found.items() if a != b]
    if differing:
        raise TrainError(
            f"{weights} holds a {inside['variant']} network whose {' and '.join(differing)} differ from what "
            f"{about_file} ships (a {variant} network): these weights are not the ones shipped; put them "
            "back, or delete both files to train it again"
        )


def trained_as(config: dict[str, Any], net: Network) -> dict[str, Any]:
    """What ``net``'s training depends on of a config (as JSON): all of it for a network that reads
    checkpoints, all but the checkpoint view (:func:`~hmp.sim.config.without_view`) for one that reads none,
    which trains alike whatever it is, so that a protocol changing only the view keeps SARL and EB-CADRL."""
    return config if preset(net.config.train.variant).checkpoints else without_view(config)


def ship(net: Network, report: Path, diagnoses: Sequence[Diagnosis]) -> None:
    """The kept weights into ``models/<name>.pt`` and the run's curves into ``reproduced/``, then (last, so
    that it names only what is there) ``models/<name>.json``: the config, dataset, checkpoint, validations
    and the diagnoses after imitation and of the kept weights."""
    weights = net.kept.read_bytes()
    write_bytes(report / "models" / f"{net.name}.pt", weights)
    write_bytes(report / "reproduced" / f"{net.name}-curves.png", (net.run / "curves.png").read_bytes())
    with (net.run / "validation.csv").open(newline="") as rows:
        validations = list(csv.DictReader(rows))
    imitated, kept = (asdict(d) for d in diagnoses)
    write_json(report / "models" / f"{net.name}.json", {
        "network": net.name, "sha256": hashlib.sha256(weights).hexdigest(), "kept": net.kept_as(),
        "run": str(net.run), "dataset": json.loads((net.run / "dataset.json").read_text()),
        "validation": validations, "diagnosis": {"imitated": imitated, "kept": kept},
        "config": net.config.as_json(),
    })  # fmt: skip


# -- the generated part of the README ------------------------------------------------------------------


def scenario_table(agents: int, by_policy: dict[str, Metrics], beside_paper: bool = True) -> list[str]:
    """Markdown rows: every policy, the paper's number after a learned one where it has one (with
    ``beside_paper``); the rates' 95 % intervals below their rows."""
    columns: list[tuple[str, str | None]] = []
    for name in by_policy:
        columns.append((name, None))
        if beside_paper and paper_value(agents, name, "SR") is not None:
            columns.append((f"{name} (paper)", name))
    lines = ["| metric | " + " | ".join(c for c, _ in columns) + " |", "|---|" + "---:|" * len(columns)]
    trials = (str(PAPER_TEST_EPISODES) if p else str(by_policy[c].episodes) for c, p in columns)
    lines.append("| trials | " + " | ".join(trials) + " |")
    rates = {"SR": "success", "CR": "collision", "timeout": "timeout"}
    for row in TABLE_ROWS:
        cells = []
        for column, paper in columns:
            if paper is not None:
                value = paper_value(agents, paper, row)
                cells.append("" if value is None else f"{value:g}")
            else:
                cells.append(table_cell(by_policy[column].row()[row]))
        lines.append(f"| {ROW_LABELS.get(row, row)} | " + " | ".join(cells) + " |")
        if row in rates:
            spans = [
                "" if p else "{:.2f}–{:.2f}".format(*getattr(by_policy[c], rates[row]).interval)
                for c, p in columns
            ]
            lines.append(f"| {row} 95 % | " + " | ".join(spans) + " |")
    return lines


def against_paper(agents: int, by_policy: dict[str, Metrics]) -> list[str]:
    """One line per learned network: how its SR, CR and WS differ from the paper's, and whether the paper's
    SR lies inside this SR's 95 % interval (so that a difference is told apart from the trials' noise)."""
    lines = []
    for name, metrics in by_policy.items():
        paper = {row: paper_value(agents, name, row) for row in ("SR", "CR", "WS")}
        if paper["SR"] is None:
            continue
        ours = metrics.row()
        low, high = metrics.success.interval
        inside = low <= paper["SR"] <= high
        deltas = ", ".join(f"{row} {ours[row]:.3f} ({ours[row] - value:+.3f})" for row, value in paper.items()
                           if value is not None)  # fmt: skip
        verdict = "inside" if inside else ("above" if paper["SR"] > high else "below")
        lines.append(f"- {name} against the paper: {deltas}; the paper's SR {paper['SR']:g} is {verdict} "
                     f"this SR's 95 % interval ({low:.3f}–{high:.3f}).")  # fmt: skip
    return lines


def compare(
    results: dict[str, list[EpisodeResult]], by_policy: dict[str, Metrics], first: str, second: str
) -> str:
    """Two policies compared, in words: their SR intervals, their successes trial by trial, and the
    difference of their weighted scores with its interval."""
    (low, high), (other_low, other_high) = (by_policy[n].success.interval for n in (first, second))
    verdict = "apart" if low > other_high or other_low > high else "overlapping"
    split = paired(results[first], results[second], "success")
    gap = score_gap(results[first], results[second])
    if round(gap.difference, 3) == 0:
        ws = f"{first}'s WS equals {second}'s to three decimals"
    else:
        order = "above" if gap.difference > 0 else "below"
        ws = f"{first}'s WS is {abs(gap.difference):.3f} {order} {second}'s"
    told = "apart from the trials' noise" if gap.apart else "not told apart from the trials' noise"
    return (f"{first} against {second}: the 95 % SR intervals are {verdict}; trial by trial, "
            f"{split.only_first} trials succeed with {first} alone, {split.only_second} with {second} alone "
            f"(McNemar p = {split.p_value:.2g}); {ws} ({gap.span}, {told})")  # fmt: skip


SCENARIO_TITLES = {
    ("test", 12): "Tables 1 and 3: test split, 12 agents per spawn",
    ("test", 3): "Table 2: test split, 3 agents per spawn",
    ("unseen", 12): "Unseen cities: held out of train and val, 12 agents per spawn",
}


def scenario_title(scenario: Scenario) -> str:
    """A table's heading: the paper's name for it, or for a leave-one-city-out table the city's."""
    name, agents = scenario
    if (city := scenario.left_out) is not None:
        return (f"Leave one city out: {city}'s train and val episodes, by {scenario.network} (trained "
                f"without them) and the shipped HMP-DRL (trained with them), {agents} agents "
                "per spawn")  # fmt: skip
    return SCENARIO_TITLES.get(scenario, f"{name} split, {agents} agents per spawn")


def compared_pairs(results: dict[str, list[EpisodeResult]]) -> list[tuple[str, str]]:
    """The pairs of :data:`COMPARED` that ``results`` holds, then each left-out network against the ORCA
    robot and against the HMP-DRL that trained on its city (what leaving it out costs)."""
    pairs = [p for p in COMPARED if p[0] in results and p[1] in results]
    left_out = [name for name in results if name.startswith(LEFT_OUT)]
    return pairs + [(name, other) for name in left_out for other in ("orca", "hmp-drl") if other in results]


def report_section(
    nets: Sequence[Network],
    about: dict[str, dict],
    tables: dict[Scenario, dict[str, Metrics]],
    outcomes: dict[Scenario, dict[str, list[EpisodeResult]]],
    protocol: str | Path,
    ablation: str | Path,
    data: DataSpec,
    folders: dict[Scenario, str],
    why: dict[Scenario, Explained],
) -> str:
    """The generated part of the report's README, the networks as their shipped JSONs (``about``) say, the
    scenarios' charts in ``reproduced/<folders[scenario]>``, the failures of those in ``why``."""
    dataset = about[nets[0].name]["dataset"]
    lines = [
        "## Reproduced with `make reproduce` (generated: edits between the markers are overwritten)",
        "",
        f"Protocol `{protocol}`, ablation `{ablation}` (R_cp = 0), faithful baselines "
        f"{', '.join(f'`configs/{v}.toml`' for v in FAITHFUL.values())} over it; data: {len(data.shards)} "
        f"shard folder(s), manifest sha256 `{dataset['manifest_sha256'][:16]}…`, "
        f"splits sha256 `{dataset['splits_sha256'][:16]}…`. Every network was trained and its weights kept "
        f"on the train and val splits with {', '.join(SEALED)} sealed; these were read once, by the "
        "shipped weights. Weighted score WS = SR − CR(A) − 2·CR(B) − 4·CR(C) − 0.5·CR(O).",
    ]
    for scenario, by_policy in tables.items():
        split, agents = scenario
        lines += ["", f"### {scenario_title(scenario)}", ""]
        lines += scenario_table(agents, by_policy, beside_paper=split == "test")
        if split == "test":
            lines += ["", *against_paper(agents, by_policy)]
        results = outcomes[scenario]
        pairs = compared_pairs(results)
        lines += ["", "Trial by trial:", "", *(f"- {compare(results, by_policy, *p)}." for p in pairs)]
        if scenario.left_out is None:  # one city: its pooled row is its row
            lines += ["", "Per city (SR / CR / timeout):", "", *per_city_table(results).splitlines()]
        lines += ["", f"![SR, CR and WS, {split}, {agents} agents](reproduced/{folders[scenario]}/bars.png)"]
        if scenario in why:
            lines += failure_lines(why[scenario], f"reproduced/{folders[scenario]}/worst")
    lines += [
        "",
        "### Diagnosis on the val split: after imitation → kept weights",
        "",
        "| network | kept | V RMSE | V bias | top-1 | top-3 | greedy SR | stall rate |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for net in nets:
        before, after = (Diagnosis(**about[net.name]["diagnosis"][k]) for k in ("imitated", "kept"))

        def pair(key: str, before: Diagnosis = before, after: Diagnosis = after) -> str:
            return f"{getattr(before, key):.3f} → {getattr(after, key):.3f}"

        sr = [d.greedy_outcomes.get("success", 0) / max(1, d.trials) for d in (before, after)]
        lines.append(f"| {net.name} | {about[net.name]['kept']} | {pair('value_rmse')} | "
                     f"{pair('value_bias')} | {pair('top1')} | {pair('top3')} | {sr[0]:.3f} → {sr[1]:.3f} | "
                     f"{pair('stall_rate')} |")  # fmt: skip
    lines += ["", "### Training curves and weights", ""]
    lines += [f"![{n.name} training curves](reproduced/{n.name}-curves.png)" for n in nets]
    lines += ["", "The kept weights: `make evaluate POLICIES=\"" + " ".join(
        f"{n.name}=reports/models/{n.name}.pt" for n in nets) + "\"` evaluates them without training; "
        "each `models/<name>.json` holds the config, dataset and checkpoint they came from."]  # fmt: skip
    return "\n".join(lines)


def failure_lines(explained: Explained, pictures: str) -> list[str]:
    """Markdown: the causes of a table's failures (:mod:`hmp.learning.failures`) and the worst five drawn,
    each captioned with its trial and cause."""
    lines = ["", "Why each failing trial failed (replayed; trials of each cause, and their share):", ""]
    lines += cause_table(explained.found, explained.trials)
    lines += ["", f"The worst of {explained.drawn_by}'s failures (on trials the ORCA robot succeeds in "
              "first, then by what they cost WS, one of each cause while causes last):", ""]  # fmt: skip
    for picture, failure in explained.pictures:
        episode, crowd = failure.trial
        lines.append(f"![{failure.cause}: {episode}, crowd {crowd}]({pictures}/{picture.name})")
    return lines


def write_section(readme: Path, section: str) -> None:
    """Put ``section`` between the markers of ``readme`` (appended with them if it has none)."""
    text = readme.read_text() if readme.exists() else ""
    block = f"{BEGIN}\n{section}\n{END}"
    if BEGIN in text and END in text:
        head, _, rest = text.partition(BEGIN)
        _, _, tail = rest.partition(END)
        text = head + block + tail
    else:
        text = text + ("\n" if text and not text.endswith("\n") else "") + block + "\n"
    write_bytes(readme, text.encode())
