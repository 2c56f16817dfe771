"""A killed run leaves no workers: ``hmp evaluate`` on two loky workers, SIGKILLed while they run episodes
of the small real Kluuvi dataset, and its workers are gone within seconds (loky's own would wait out an
idle timeout of minutes, each holding its memory)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil

from pipeline.frozen.dataset import Dataset


def test_the_workers_of_a_killed_evaluation_end_with_it(kluuvi_dataset: Dataset, tmp_path: Path) -> None:
    args = [sys.executable, "-m", "hmp", "evaluate", "--data", *map(str, kluuvi_dataset.shard_dirs),
            "--policies", "orca", "path", "--crowds", "4", "--jobs", "2",
            "--out", str(tmp_path / "eval")]  # fmt: skip
    run = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parent = psutil.Process(run.pid)
    deadline, workers = time.monotonic() + 120, []
    while time.monotonic() < deadline and run.poll() is None:
        workers = parent.children(recursive=True)  # loky's workers and its resource trackers
        running = [p for p in workers if "popen_loky" in " ".join(p.cmdline()) and p.cpu_times().user > 1]
        if running:  # episodes under way
            break
        time.sleep(0.2)
    assert run.poll() is None and len(workers) >= 3, "the evaluation ended before its workers ran"
    os.kill(run.pid, signal.SIGKILL)
    run.wait()
    alive = psutil.wait_procs(workers, timeout=10)[1]
    assert not alive, f"{[' '.join(p.cmdline())[:80] for p in alive]} outlived their killed parent"
