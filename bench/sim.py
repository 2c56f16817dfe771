"""Simulator speed: env steps with the 81-action look-ahead at 12 and 24 agents, with the crowd's routing
"straight" and "path" beside the first crowd ("before": straight, one batch of 64 spawn tries, the same
crowd as that code's), and RVO2's incremental step against rebuilding the RVO2 simulator every step
(CrowdNav's way), as ratios in one run. ``--aims`` instead times the look-ahead under each checkpoint aim
(the paper's, ``visible``, ``visible`` with a 0.5 m margin) at 12 agents, as ratios to the paper's.

On the Helsinki dataset's 200 m maps (``make dataset CITY=helsinki`` first): every fourth episode, each
cut at 240 steps (three spawns) so that a run sees many maps. The robot follows the best look-ahead reward
each step, so both ``step`` and ``lookahead`` run as they do in training. Medians leave out the spawn steps
(one in 80); the mean of step + look-ahead counts them (a map's routing grid is built in ``reset``, not
timed: bench/crowd.py times it). Each setting runs ``--repeats`` times, alternating; the best run counts.

Usage: ``.venv/bin/python bench/sim.py [--steps 2400] [--repeats 3] [--aims]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import pyrvo

from hmp.sim.checkpoints import CheckpointConfig
from hmp.sim.config import SimConfig
from hmp.sim.crowd import CrowdConfig, add_rvo_agent
from hmp.sim.env import CrowdNavEnv
from hmp.sim.obstacles import rvo_rings
from pipeline.frozen.dataset import Dataset


def run_env(env: CrowdNavEnv, episodes: list[str], steps: int, episode_steps: int) -> dict[str, float]:
    """Median milliseconds of step() and lookahead(), the mean of both together, and the mean number of
    agents alive; an episode ends at its outcome or after ``episode_steps``, so that the run sees many
    maps."""
    step_ms, look_ms, alive = [], [], []
    env.reset(seed=0, options={"episode": episodes[0]})
    done_episodes = 0
    for _ in range(steps):
        start = time.perf_counter()
        rewards = env.lookahead().reward
        look_ms.append(1000 * (time.perf_counter() - start))
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(int(np.argmax(rewards)))
        step_ms.append(1000 * (time.perf_counter() - start))
        alive.append(len(env.crowd))
        if terminated or truncated or env.steps >= episode_steps:
            done_episodes += 1
            env.reset(seed=done_episodes, options={"episode": episodes[done_episodes % len(episodes)]})
    return {
        "step": float(np.median(step_ms)),
        "lookahead": float(np.median(look_ms)),
        "mean": float(np.mean(step_ms) + np.mean(look_ms)),
        "alive": float(np.mean(alive)),
    }


def rebuild_step(env: CrowdNavEnv) -> None:
    """One RVO2 step the CrowdNav way: a new simulator with the obstacles and every agent, then do_step."""
    crowd, cfg = env.crowd, env.crowd.config
    low = crowd.positions.min(axis=0) - cfg.obstacle_margin_m
    high = crowd.positions.max(axis=0) + cfg.obstacle_margin_m
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(cfg.dt_s)
    for ring in rvo_rings(list(crowd.obstacles.clip((*low.tolist(), *high.tolist())).polygons)):
        sim.add_obstacle(ring.tolist())
    sim.process_obstacles()
    for position, velocity, radius, speed, goal in zip(
        crowd.positions, crowd.velocities, crowd.radii, crowd.preferred_speeds, crowd.goals, strict=True
    ):
        slot = add_rvo_agent(sim, cfg, position, radius, speed, velocity)
        to_goal = goal - position
        sim.set_agent_pref_velocity(slot, (to_goal / max(np.linalg.norm(to_goal), 1e-9) * speed).tolist())
    sim.do_step()


def rvo_ratio(env: CrowdNavEnv, repeats: int = 200) -> tuple[float, float]:
    """Median ms of the crowd's incremental step and of a rebuild-every-step step, on the same crowd."""
    incremental, rebuilt = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        rebuild_step(env)
        rebuilt.append(1000 * (time.perf_counter() - start))
        start = time.perf_counter()
        env.crowd.step()
        incremental.append(1000 * (time.perf_counter() - start))
        if len(env.crowd) < 4:
            env.crowd.spawn(env.robot.position, env.goal)
    return float(np.median(incremental)), float(np.median(rebuilt))


def aim_ratios(dataset: Dataset, episodes: list[str], steps: int, repeats: int, episode_steps: int) -> None:
    """The look-ahead's median ms under each aim, the best of ``repeats`` runs taken in turn."""
    aims = {
        "checkpoint": CheckpointConfig(),
        "visible": CheckpointConfig(aim="visible"),
        "visible, 0.5 m margin": CheckpointConfig(aim="visible", aim_margin_m=0.5),
    }
    envs = {name: CrowdNavEnv(dataset, SimConfig(checkpoints=aim)) for name, aim in aims.items()}
    for env in envs.values():
        run_env(env, episodes, 100, episode_steps)
    best = dict.fromkeys(envs, np.inf)
    for _ in range(repeats):
        for name, env in envs.items():
            best[name] = min(best[name], run_env(env, episodes, steps, episode_steps)["lookahead"])
    for name, ms in best.items():
        print(f"aim {name:<24}look-ahead {ms:.3f} ms ({ms / best['checkpoint']:.2f}x the paper's)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2400)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--episode-steps", type=int, default=240)
    parser.add_argument("--shards", type=Path, default=Path("data/helsinki/shards"))
    parser.add_argument("--aims", action="store_true", help="time the checkpoint aims instead")
    args = parser.parse_args()
    dataset = Dataset([args.shards])
    episodes = dataset.episode_ids()[::4]
    if args.aims:
        aim_ratios(dataset, episodes, args.steps, args.repeats, args.episode_steps)
        return
    crowds = {
        "12 per spawn (paper)": CrowdConfig(),
        "24 per spawn": CrowdConfig(adults_per_spawn=8, bicycles_per_spawn=8, children_per_spawn=8),
    }
    print(f"{len(episodes)} Helsinki episodes, {args.steps} steps each setting, best of {args.repeats}")
    print(
        f"{'crowd':<22}{'setting':<10}{'alive':>7}{'step ms':>9}{'look-ahead ms':>15}{'both ms':>9}"
        f"{'steps/s':>9}{'mean both ms':>14}"
    )
    envs: dict[str, CrowdNavEnv] = {}
    for name, crowd in crowds.items():
        variants = {
            "before": dataclasses.replace(crowd, routing="straight", spawn_tries=64),
            "straight": dataclasses.replace(crowd, routing="straight"),
            "path": dataclasses.replace(crowd, routing="path"),
        }
        envs = {
            routing: CrowdNavEnv(dataset, SimConfig(crowd=variant)) for routing, variant in variants.items()
        }
        for env in envs.values():
            run_env(env, episodes, 100, args.episode_steps)  # warm-up: compiled kernels, caches
        runs: dict[str, list[dict[str, float]]] = {routing: [] for routing in envs}
        for _ in range(args.repeats):
            for routing, env in envs.items():
                runs[routing].append(run_env(env, episodes, args.steps, args.episode_steps))
        both: dict[str, tuple[float, float]] = {}
        for routing, results in runs.items():
            r = min(results, key=lambda result: result["step"] + result["lookahead"])
            mean = min(result["mean"] for result in results)
            both[routing] = (r["step"] + r["lookahead"], mean)
            median = both[routing][0]
            timings = f"{r['step']:>9.3f}{r['lookahead']:>15.3f}{median:>9.3f}{1000 / median:>9.0f}"
            print(f"{name:<22}{routing:<10}{r['alive']:>7.1f}{timings}{mean:>14.3f}")
        for routing in ("straight", "path"):
            ratios = [new / old for new, old in zip(both[routing], both["before"], strict=True)]
            print(f"{'':<22}{routing} / before: median both {ratios[0]:.2f}x, mean both {ratios[1]:.2f}x")
    env = envs["straight"]
    env.reset(seed=1, options={"episode": episodes[1]})
    incremental, rebuilt = rvo_ratio(env)
    print(
        f"RVO2 step with {len(env.crowd)}-ish agents: incremental {incremental:.3f} ms, rebuilt every step "
        f"{rebuilt:.3f} ms ({rebuilt / incremental:.1f}x)"
    )


if __name__ == "__main__":
    main()
