"""An experiment's campaigns driven by several processes (`umat-al experiment --jobs N`).

`run_workers` deals the campaigns out in contiguous groups (`deal`) and starts one
`python -m pipelines.experiment CONFIG` per group, one torch thread each; they share nothing but
the catalog (its URL goes by the environment, never the command line) and write each its own
campaigns' records.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict

from pipelines.comparison import Unit
from pipelines.experiment_config import ExperimentConfig
from umat_al.errors import UmatError

#: The environment variable that gives a worker process its catalog's URL.
WORKER_DB = "UMAT_AL_EXPERIMENT_DB"


def deal(units: list[Unit], jobs: int) -> list[list[Unit]]:
    """`units` in at most `jobs` contiguous groups of nearly equal size.

    Contiguous in the seed-by-seed order: the strategies of one seed mostly land in one
    worker, which trains their shared rounds once and reuses the model for the others.
    """
    n = min(jobs, len(units))
    size, extra = divmod(len(units), n)
    groups, start = [], 0
    for i in range(n):
        end = start + size + (1 if i < extra else 0)
        groups.append(units[start:end])
        start = end
    return groups


def label(unit: Unit, config: ExperimentConfig) -> str:
    """A campaign as the worker lines name it: its strategy, and its seed when there are several."""
    return unit.strategy if len(config.seed_list) == 1 else f"{unit.strategy} (seed {unit.seed})"


def worker_config(fields: dict) -> ExperimentConfig:
    """A worker's ExperimentConfig from the JSON its parent passed (the catalog from WORKER_DB)."""
    from pathlib import Path

    return ExperimentConfig(**{**fields, "library": Path(fields["library"]), "db": os.environ[WORKER_DB]})


def run_workers(config: ExperimentConfig, url: str, units: list[Unit], jobs: int, *,
                log: Callable[[str], None]) -> None:
    """Drive `units` in `jobs` worker processes (`python -m pipelines.experiment CONFIG`)."""
    groups = deal(units, jobs)
    # cores are shared out by processes, not threads; the URL goes by the environment, not the
    # command line, which every user of the machine can read (`ps`) with its password
    env = {**os.environ, "OMP_NUM_THREADS": "1", WORKER_DB: url}
    procs = []
    for group in groups:
        worker = {**asdict(config), "library": str(config.library), "db": None,
                  "records": str(config.records_root), "units": [[u.strategy, u.seed] for u in group]}
        log(f"worker {len(procs) + 1} of {len(groups)}: {', '.join(label(u, config) for u in group)}")
        procs.append((group, subprocess.Popen([sys.executable, "-m", "pipelines.experiment", json.dumps(worker)],
                                              env=env)))
    failed = [(group, proc.wait()) for group, proc in procs]
    failed = [(group, rc) for group, rc in failed if rc != 0]
    if failed:
        raise UmatError("experiment workers failed: "
                        + "; ".join(f"{', '.join(label(u, config) for u in g)} (exit {rc})" for g, rc in failed)
                        + "; run the same command again to carry on")
