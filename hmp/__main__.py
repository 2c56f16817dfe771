"""``python -m hmp``: the command line of the simulator, training and evaluation (README: "The simulator").

``render`` draws one episode of a policy, ``evaluate`` runs policies on a split and writes the paper's table,
``diagnose`` measures a saved network against the ORCA teacher, ``train`` runs Algorithm 1 into a run folder,
resuming it, ``reproduce`` trains and evaluates the report's networks and rewrites its tables,
``failures`` replays a trained network's failed trials of an evaluation and says why each failed (drawing
the worst), ``export onnx`` writes a saved network for the torch-free planner (:mod:`hmp.onnx_planner`);
``--help`` on each lists its options.
"""

from __future__ import annotations

import argparse
import errno
import json
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from hmp.config_files import sections_of, with_defaults
from hmp.data import SEALED, DataSpec
from hmp.errors import EvaluationError, HmpError
from hmp.evaluation.evaluate import evaluate as run_evaluation
from hmp.evaluation.evaluate import load_results
from hmp.evaluation.metrics import markdown_table, paired, per_city_table, score_gap, summarise
from hmp.evaluation.render import render_episode
from hmp.evaluation.report import write_report
from hmp.learning.config import DEVICES, VARIANTS, HmpConfig, load_config
from hmp.learning.diagnose import diagnose as run_diagnosis
from hmp.learning.export import export_onnx
from hmp.learning.failures import WORST, cause_table, draw, worst
from hmp.learning.failures import failures as failed_trials
from hmp.learning.saved import TrainedPolicy, policy_source
from hmp.learning.train import train as run_training
from hmp.reproduce import ABLATION_OVERLAY
from hmp.reproduce import reproduce as run_reproduction
from hmp.sim.config import AGENTS_PER_SPAWN, SimConfig, with_agents_per_spawn
from hmp.sim.controllers import POLICIES, PolicySource
from hmp.sim.env import CrowdNavEnv
from hmp.sim.rollout import EpisodeResult
from pipeline.base.arguments import exit_with, parse
from pipeline.base.backends import BACKENDS, Backend
from pipeline.base.errors import DatasetError, DiskFullError, PipelineError, disk_full, free_bytes
from pipeline.frozen.dataset import Dataset

LOCKSTEP = "episodes a worker runs side by side, their networks' values in one pass (same results)"
"""``--envs-per-worker``'s help."""
AGENTS = "agents per spawn: 12 (4+4+4) or 3 (1+1+1); default: the config's"
"""``--agents``' help."""


def parser() -> argparse.ArgumentParser:
    """The argument parser, one sub-command per task."""
    top = argparse.ArgumentParser(prog="python -m hmp", description="The HMP crowd-navigation simulator.")
    commands = top.add_subparsers(dest="command", required=True)
    render_arguments(commands.add_parser("render", help="run a policy on one episode and draw it"))
    evaluate_arguments(commands.add_parser("evaluate", help="the paper's metrics of policies on a split"))
    diagnose_arguments(
        commands.add_parser(
            "diagnose", help="a saved network against the ORCA teacher: V's error, action agreement, stalls"
        )
    )
    train_arguments(
        commands.add_parser("train", help="imitation learning, then deep V-learning (Algorithm 1)")
    )
    reproduce_arguments(
        commands.add_parser(
            "reproduce",
            help="train SARL, EB-CADRL, HMP-DRL, the R_cp = 0 ablation and the path-informed baselines with "
            "the test splits sealed, then evaluate the frozen networks and write the report",
        )
    )
    failures_arguments(
        commands.add_parser(
            "failures", help="why a trained network's trials of an evaluation failed, and the worst drawn"
        )
    )
    export_arguments(commands.add_parser("export", help="write a trained network for a robot to run"))
    return top


def render_arguments(render: argparse.ArgumentParser) -> None:
    """``render``: one episode, its policy and how it is drawn."""
    render.add_argument("--data", type=Path, required=True, help="a shards folder (data/<city>/shards)")
    render.add_argument("--splits", type=Path, default=None, help="a splits table (optional)")
    render.add_argument(
        "--episode", default=None, help="episode id, e.g. helsinki/r0000c0000/0 (default: the shards' first)"
    )
    render.add_argument(
        "--policy",
        default="orca",
        help=f"a baseline by name, {', '.join(POLICIES)} (path: the blind path follower; orca: the ORCA "
        "robot; orca-goal: the ORCA robot driving to the goal, blind to the path), a shipped network by name "
        "(hmp-drl: reports/models/hmp-drl.pt), or a saved model as a .pt path or NAME=CHECKPOINT",
    )
    render.add_argument(
        "--out", type=Path, required=True, help="the .gif to write; its still (.png) and .mp4 take its stem"
    )
    render.add_argument("--config", default="paper", help="a config name under configs/ or a .toml path")
    render.add_argument("--seed", type=int, default=0, help="the episode's seed (crowd spawning)")
    render.add_argument("--every", type=int, default=4, help="draw every n-th step")
    render.add_argument("--size", type=int, default=600, help="frame side in pixels")


def evaluate_arguments(evaluate: argparse.ArgumentParser) -> None:
    """``evaluate``: the policies, the episodes and crowds they run, and where."""
    evaluate.add_argument("--data", type=Path, nargs="+", required=True, help="shards folders")
    evaluate.add_argument("--splits", type=Path, default=None, help="a splits table (for --split)")
    evaluate.add_argument("--split", default=None, help="train, val, test or unseen (needs --splits)")
    evaluate.add_argument(
        "--policies",
        nargs="+",
        default=["orca", "path"],
        help="the baselines orca (the ORCA robot, the imitation teacher), path (the blind path follower) and "
        "orca-goal, shipped networks by name (hmp-drl, sarl, ...: reports/models/NAME.pt), saved models as "
        "a .pt path or NAME=CHECKPOINT; default: orca path",
    )
    evaluate.add_argument("--agents", type=int, choices=sorted(AGENTS_PER_SPAWN), default=None, help=AGENTS)
    evaluate.add_argument("--episodes", type=int, default=None, help="evaluate a seeded sample of N")
    evaluate.add_argument("--seed", type=int, default=0, help="crowd seeds and the episode sample")
    crowds = "crowds per episode: each (episode, crowd) is one trial, for tighter intervals on a small split"
    evaluate.add_argument("--crowds", type=int, default=1, help=crowds)
    evaluate.add_argument("--config", default="paper", help="a config name under configs/ or a .toml path")
    compare = "a policy's name: compare its outcomes with every other policy's trial by trial (McNemar)"
    evaluate.add_argument("--compare", default=None, help=compare)
    evaluate.add_argument("--out", type=Path, required=True, help="records and tables go here")
    evaluate.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")
    evaluate.add_argument("--device", choices=DEVICES, default="cpu", help="where networks' values run")
    evaluate.add_argument("--envs-per-worker", type=int, default=1, help=LOCKSTEP)
    evaluate.add_argument("--backend", choices=BACKENDS, default=Backend().name)
    evaluate.add_argument("--scheduler", default=Backend().scheduler, help="a Dask scheduler address")


def diagnose_arguments(diagnose: argparse.ArgumentParser) -> None:
    """``diagnose``: the saved network, the held-out episodes and crowds it is diagnosed on."""
    diagnose.add_argument("--data", type=Path, nargs="+", required=True, help="shards folders")
    diagnose.add_argument("--splits", type=Path, required=True, help="a splits table")
    diagnose.add_argument("--split", default="val", help="held-out episodes: val (default) or test")
    diagnose.add_argument("--checkpoint", type=Path, required=True, help="best.pt, final.pt or a saved model")
    diagnose.add_argument("--episodes", type=int, default=None, help="a seeded sample of N episodes")
    diagnose.add_argument("--crowds", type=int, default=1, help="crowds per episode")
    diagnose.add_argument("--agents", type=int, choices=sorted(AGENTS_PER_SPAWN), default=None, help=AGENTS)
    diagnose.add_argument("--seed", type=int, default=0, help="crowd seeds and the episode sample")
    diagnose.add_argument("--config", default="paper", help="a config name under configs/ or a .toml path")
    diagnose.add_argument("--out", type=Path, default=None, help="write the summary and every trial (JSON)")
    diagnose.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")


def failures_arguments(failures: argparse.ArgumentParser) -> None:
    """``failures``: the evaluation, the network whose failed trials it replays, and how many are drawn."""
    failures.add_argument(
        "--evaluation", type=Path, required=True,
        help="an evaluation folder: hmp evaluate's --out, or reports/reproduced/<table>",
    )  # fmt: skip
    failures.add_argument(
        "--policy", default="hmp-drl",
        help="the trained network as the evaluation ran it: a shipped one by name (hmp-drl: "
        "reports/models/hmp-drl.pt), a .pt path or NAME=CHECKPOINT",
    )  # fmt: skip
    failures.add_argument("--data", type=Path, nargs="+", required=True, help="the shards it ran on")
    failures.add_argument("--splits", type=Path, default=None, help="the splits table it ran with, if any")
    failures.add_argument(
        "--draw", type=int, default=WORST, help="the worst N failures drawn into <evaluation>/worst-<name>/"
    )
    failures.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")


def train_arguments(train: argparse.ArgumentParser) -> None:
    """``train``: the config, the data and the run folder, and what overrides the config."""
    train.add_argument("--config", required=True, help="a config name under configs/ or a .toml path")
    train.add_argument("--data", type=Path, nargs="+", required=True, help="shards folders")
    train.add_argument("--splits", type=Path, required=True, help="the splits table (train and val)")
    train.add_argument("--out", type=Path, required=True, help="the run directory (resumed if it exists)")
    train.add_argument("--variant", choices=VARIANTS, default=None, help="overrides [train] variant")
    train.add_argument("--jobs", type=int, default=None, help="worker processes (default: [train] workers)")
    train.add_argument("--device", choices=DEVICES, default=None, help="overrides [train] device")
    train.add_argument("--envs-per-worker", type=int, default=None, help="overrides [train] envs_per_worker")
    train.add_argument("--backend", choices=BACKENDS, default=Backend().name)
    train.add_argument("--scheduler", default=Backend().scheduler, help="a Dask scheduler address")


def reproduce_arguments(reproduce: argparse.ArgumentParser) -> None:
    """``reproduce``: the protocol and its ablation, the data, where runs and the report go, how much."""
    reproduce.add_argument(
        "--protocol", default="protocol", help="the training config (name or .toml path; default: protocol)"
    )
    reproduce.add_argument(
        "--ablation",
        default=ABLATION_OVERLAY,
        help=f"an overlay over the protocol that sets [reward] checkpoint = 0 and nothing else "
        f"(default: {ABLATION_OVERLAY})",
    )
    reproduce.add_argument("--data", type=Path, nargs="+", required=True, help="shards folders")
    reproduce.add_argument("--splits", type=Path, required=True, help="the splits table (train, val, test)")
    reproduce.add_argument("--runs", type=Path, default=Path("runs"), help="run and evaluation folders")
    reproduce.add_argument("--report", type=Path, default=Path("reports"), help="the report folder")
    reproduce.add_argument(
        "--episodes", type=int, default=None, help="a seeded sample of N episodes of each test split"
    )
    reproduce.add_argument(
        "--crowds", type=int, default=None, help="crowds per episode (default: 1 000 test, 300 unseen trials)"
    )
    reproduce.add_argument("--diagnosis-episodes", type=int, default=40, help="val episodes diagnosed")
    reproduce.add_argument("--jobs", type=int, default=0, help="worker processes (0: one per core)")
    reproduce.add_argument(
        "--only", nargs="+", default=None, metavar="NETWORK",
        help="train, diagnose and ship only these networks (sarl, eb-cadrl, hmp-drl, hmp-drl-no-r-cp, "
        "sarl-path, eb-cadrl-path, hmp-drl-loco-CITY), "
        "evaluating nothing: one process each side by side, or one machine each",
    )  # fmt: skip
    reproduce.add_argument(
        "--leave-one-out", nargs="+", default=[], metavar="CITY",
        help="cities each left out of a network's train and val (HMP-DRL trained without it, named "
        "hmp-drl-loco-CITY) and measured on them: the leave-one-city-out tables (default: none; make "
        "reproduce: LOCO)",
    )  # fmt: skip


def export_arguments(export: argparse.ArgumentParser) -> None:
    """``export onnx NETWORK --out FILE``: the network in another runtime's format."""
    formats = export.add_subparsers(dest="format", required=True)
    onnx = formats.add_parser(
        "onnx",
        help="the value network as an ONNX file, for the torch-free planner (numpy and onnxruntime)",
        description="The value network as one ONNX file that describes itself: its metadata holds the "
        "per-step discount, the feature sizes, the reward and checkpoint view it was trained with and the "
        "source's sha256. hmp.onnx_planner.OnnxPlanner acts with it as hmp does (README.md shows how).",
    )
    onnx.add_argument(
        "network",
        help="a shipped network by name (hmp-drl: reports/models/hmp-drl.pt), or a saved model as a .pt path "
        "or NAME=CHECKPOINT",
    )
    onnx.add_argument("--out", type=Path, required=True, help="the .onnx file to write")


def export(args: argparse.Namespace) -> None:
    print(export_onnx(args.network, args.out))


def render(args: argparse.Namespace) -> None:
    if args.out.suffix.lower() != ".gif":
        raise HmpError(
            f"--out {args.out}: the render is a GIF; give a .gif path (its still is written beside it as "
            ".png, and an .mp4 where ffmpeg is)"
        )
    env, source = render_env(args)
    episode = args.episode or first_episode(env.dataset, args.data)
    done = render_episode(env, source.make(), episode, args.out, args.seed, args.every, args.size)
    outcome = done.result
    print(f"{outcome.episode_id}: {outcome.outcome} {outcome.hit or ''} after {outcome.elapsed_s:.2f} s; "
          f"the PNG is frame {done.still} of {done.frames}, {done.still_reason}")  # fmt: skip
    for path in (done.gif, done.png, done.mp4):
        if path is not None:
            print(path)


def render_env(args: argparse.Namespace) -> tuple[CrowdNavEnv, PolicySource]:
    """The env ``render`` runs: ``--config``'s task, seen and scored as ``--policy`` was trained to (a saved
    network's checkpoint view and look-ahead reward, as ``evaluate`` runs it), and that policy."""
    source = policy_source(args.policy)
    config = source.observing(load_config(args.config))
    return CrowdNavEnv(Dataset([args.data], splits=args.splits), config), source


def first_episode(dataset: Dataset, data: Path) -> str:
    """The episode ``render`` draws when none is named: the shards' first, by id."""
    ids = dataset.episode_ids()
    if not ids:
        raise HmpError(f"{data} holds no episodes to render")
    return ids[0]


def config_of(args: argparse.Namespace) -> HmpConfig:
    """``--config``, with ``--agents`` per spawn if given."""
    config = load_config(args.config)
    return config if args.agents is None else with_agents_per_spawn(config, args.agents)


def evaluate(args: argparse.Namespace) -> None:
    if args.split is not None and args.splits is None:
        raise EvaluationError(
            f"--split {args.split} needs --splits, the splits table that says which episodes are "
            f"{args.split} (data/<city>/splits/splits.parquet, or data/train-data/splits/splits.parquet)"
        )
    config = config_of(args)
    policies = [policy_source(p, args.device) for p in args.policies]
    names = [p.name for p in policies]
    if args.compare is not None and args.compare not in names:
        raise EvaluationError(f"--compare {args.compare}: not one of the policies ({', '.join(names)})")
    results = run_evaluation(
        DataSpec(tuple(args.data), args.splits),
        policies,
        args.out,
        config,
        split=args.split,
        episodes=args.episodes,
        seed=args.seed,
        backend=Backend(args.backend, args.scheduler, args.jobs),
        crowds=args.crowds,
        lanes=args.envs_per_worker,
    )
    by_policy = {name: summarise(r) for name, r in results.items()}
    crowd = config.crowd
    agents = crowd.adults_per_spawn + crowd.bicycles_per_spawn + crowd.children_per_spawn
    trials = len(next(iter(results.values())))
    episodes = (
        f"{trials // args.crowds} episodes × {args.crowds} crowds"
        if args.crowds > 1
        else f"{trials} episodes"
    )
    which = f"{args.split} split" if args.split else "every episode of the shards (no --splits: train too)"
    title = f"{which}, {episodes}, {agents} agents per spawn"
    print(title)
    print(markdown_table(by_policy))
    print("\nPer city (SR / CR / timeout):\n\n" + per_city_table(results))
    if args.compare is not None:
        print("\n".join(comparisons(results, args.compare)))
    for path in write_report(by_policy, args.out, title, results).values():
        print(path)


def comparisons(results: dict[str, list[EpisodeResult]], name: str) -> list[str]:
    """``name`` against every other policy, trial by trial: each outcome, and the weighted score."""
    lines = []
    for other in (o for o in results if o != name):
        for outcome in ("success", "collision", "timeout"):
            split = paired(results[name], results[other], outcome)
            lines.append(f"{outcome}: {split.only_first} trials with {name} alone, {split.only_second} with "
                         f"{other} alone, of {split.trials} (McNemar p = {split.p_value:.3g})")  # fmt: skip
        gap = score_gap(results[name], results[other])
        lines.append(f"WS: {name} − {other} = {gap.difference:+.3f} ({gap.span})")
    return lines


def diagnose(args: argparse.Namespace) -> None:
    summary = run_diagnosis(
        DataSpec(tuple(args.data), args.splits),
        config_of(args),
        args.checkpoint,
        args.out,
        split=args.split,
        episodes=args.episodes,
        crowds=args.crowds,
        seed=args.seed,
        backend=Backend(jobs=args.jobs),
    )
    print("\n".join(summary.lines()))
    if args.out is not None:
        print(args.out)


def train(args: argparse.Namespace) -> None:
    config = load_config(args.config)
    chosen = {"variant": args.variant, "device": args.device, "envs_per_worker": args.envs_per_worker}
    overrides = {key: value for key, value in chosen.items() if value is not None}
    if overrides:
        config = replace(config, train=replace(config.train, **overrides))
    jobs = config.train.workers if args.jobs is None else args.jobs
    data = DataSpec(tuple(args.data), args.splits, sealed=SEALED)  # training reads train and val alone
    run = run_training(data, config, args.out, Backend(args.backend, args.scheduler, jobs))
    best = max(run.log.validations, key=lambda v: v["WS"], default=None)
    print(f"{args.out}: {run.episodes} V-learning episodes; best validation {best}")
    print(args.out / "best.pt")


def reproduce(args: argparse.Namespace) -> None:
    tables = run_reproduction(
        DataSpec(tuple(args.data), args.splits),
        args.protocol,
        args.ablation,
        args.runs,
        args.report,
        Backend(jobs=args.jobs),
        episodes=args.episodes,
        crowds=args.crowds,
        diagnosis_episodes=args.diagnosis_episodes,
        only=args.only,
        leave_out=args.leave_one_out,
    )
    if tables is None:
        print(f"shipped {', '.join(args.only)} into {args.report / 'models'}")
        return
    for (split, agents), by_policy in tables.items():
        print(f"{split} split, {agents} agents per spawn")
        print(markdown_table(by_policy))
    print(args.report / "README.md")


def failures(args: argparse.Namespace) -> None:
    folder, source = args.evaluation, policy_source(args.policy)
    record = folder / "evaluation.json"
    if not record.is_file():
        raise EvaluationError(
            f"{folder}: no evaluation.json, so no evaluation folder (hmp evaluate's --out, or "
            "reports/reproduced/<table>)"
        )
    if not isinstance(source, TrainedPolicy):
        raise EvaluationError(f"--policy {args.policy}: only a trained network's failures are replayed")
    held = json.loads((folder / "policies.json").read_text())
    if held.get(source.name) != source.identity:
        raise EvaluationError(
            f"{folder} holds no records of {source.name} made by {source.checkpoint} (its policies: "
            f"{', '.join(held)}); name the network as the evaluation ran it"
        )
    settings = json.loads(record.read_text())
    config = sections_of(with_defaults(settings["config"], SimConfig().simulation), SimConfig, str(record))
    results = load_results(folder, [source.name, *(["orca"] if "orca" in held else [])], crowds=None)
    ours = results[source.name]
    data, backend = DataSpec(tuple(args.data), args.splits), Backend(jobs=args.jobs)
    kept = folder / "failures" / f"{source.name}.json"
    found = failed_trials(data, config, source.checkpoint, ours, settings["seed"], backend, kept)
    print(f"{source.name}: {len(found)} of {len(ours)} trials failed in {folder} (causes kept in {kept})")
    print("\n".join(cause_table({source.name: found}, {source.name: len(ours)})))
    chosen = worst(found, results.get("orca", []), n=args.draw)
    drawn = draw(data, config, source.checkpoint, chosen, settings["seed"], folder / f"worst-{source.name}")
    for picture, failure in zip(drawn, chosen, strict=True):
        print(f"{picture}: {failure.cause} ({failure.trial[0]}, crowd {failure.trial[1]})")


COMMANDS = {"render": render, "evaluate": evaluate, "diagnose": diagnose, "train": train,
            "reproduce": reproduce, "failures": failures, "export": export}  # fmt: skip


STOPPED = {
    "train": "the training stopped; its last checkpoint is kept: free space and run it again to resume",
    "evaluate": "the evaluation stopped; the records written are kept: free space and run it again to resume",
    "reproduce": "make reproduce stopped; what it trained, shipped and evaluated is kept: free space and run "
    "it again to resume",
    "diagnose": "the diagnosis stopped: free space and run it again",
    "render": "nothing was drawn: free space and run it again",
    "export": "nothing was written: free space and run it again",
    "failures": "the causes replayed so far are not kept: free space and run it again",
}
"""What a full disk left of each command's work (every file is written atomically, so nothing is half)."""


AT_LEAST = {"episodes": 1, "seed": 0, "crowds": 1, "jobs": 0, "envs_per_worker": 1, "every": 1, "size": 64,
            "diagnosis_episodes": 1, "draw": 0}  # fmt: skip
"""The least value of each numeric option (those a command has), checked before any work."""


def check_options(args: argparse.Namespace) -> None:
    """One line for the first option below its least value (a count, a seed, a size)."""
    for name, least in AT_LEAST.items():
        value = getattr(args, name, None)
        if value is not None and value < least:
            raise HmpError(f"--{name.replace('_', '-')} {value}: must be at least {least}")


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(parser(), argv)
    try:
        check_options(args)
        COMMANDS[args.command](args)
    except (HmpError, DatasetError, PipelineError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        code = disk_full(exc)  # also when a clean-up met the full disk again while handling it
        if code is None:
            raise
        where = Path(getattr(args, "out", None) or getattr(args, "runs", None) or ".")
        full = DiskFullError(str(where), free_bytes(where), STOPPED[args.command], quota=code == errno.EDQUOT)
        print(f"error: {full}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    exit_with(main)
