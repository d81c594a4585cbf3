"""The README's demo: a synthetic library, imported into a fresh catalog, driven through
active-learning rounds with the simulated gonioreflectometer, ending with the round report.

Runs the same `umat-al` commands a curator would type, printing each one first.
`python -m pipelines.demo [--dir demo] [--n 280] [--size 256] [--budgets 10,20] [--steps 1500] [--epochs 200]`
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from catalog import queries
from catalog.db import open_catalog
from umat_al.io import atomic_bytes


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    print(f"\n$ umat-al {shlex.join(args)}", flush=True)
    exe = Path(sys.executable).with_name("umat-al")
    return subprocess.run([str(exe), *args], check=check)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="./run demo", description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, default=Path("demo"), help="working folder (default ./demo)")
    ap.add_argument("--n", type=int, default=280)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--budgets", default="10,20")
    ap.add_argument("--steps", type=int, default=1500, help="most training steps a round may take (default 1500)")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--epochs", type=int, default=200, help="passes over each round's materials (default 200)")
    ap.add_argument("--fresh", action="store_true", help="delete the demo folder first")
    a = ap.parse_args(argv)

    if a.fresh and a.dir.exists():
        shutil.rmtree(a.dir)
    a.dir.mkdir(parents=True, exist_ok=True)
    lib, db = a.dir / "library", str(a.dir / "umat-al.db")
    manifest = lib / "manifest.csv"
    if not manifest.exists():
        sh("synth", "--out", str(lib), "--n", str(a.n), "--size", str(a.size), "--seed", "0")
    sh("init", "--db", db)
    sh("import", "scans", "--manifest", str(manifest), "--db", db)
    # The lab has measured the test split (it is what every round is evaluated on).
    test_codes = _test_codes(db)
    rows = [r for r in csv.DictReader(open(manifest)) if r["code"] in test_codes]
    if not rows:
        print("the library is too small for a test split (~10% per family): use --n 140 or more")
        return 1
    test_manifest = lib / "test_split.csv"
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=list(rows[0].keys()))
    w.writeheader()
    w.writerows(rows)
    atomic_bytes(test_manifest, text.getvalue().encode())
    sh("import", "measurements", "--manifest", str(test_manifest), "--instrument", "simulated", "--db", db)
    sh("status", "--db", db)

    # the rounds' own recipe (pipelines.recipe.ROUND_TRAIN) with 200 passes over each round's
    # materials instead of 300, so that the demo fits ~10 minutes on two cores
    sh("campaign", "create", "demo", "--strategy", "sigma_brdf", "--budgets", a.budgets, "--preset", a.preset,
       "--steps", str(a.steps), "--seed", "0", "--set", f"epochs={a.epochs}", "--set", "samples=12", "--db", db,
       check=False)
    for _ in range(2 * len(a.budgets.split(",")) + 2):
        sh("round", "run", "--campaign", "demo", "--db", db)
        state = subprocess.run([str(Path(sys.executable).with_name("umat-al")), "round", "status", "--campaign",
                                "demo", "--json", "--db", db], capture_output=True, text=True, check=True)
        if json.loads(state.stdout).get("campaign_done"):
            break
        sh("next", "--campaign", "demo", "--k", "5", "--db", db)
        sh("simulate-lab", "--library", str(lib), "--campaign", "demo", "--db", db)
    sh("campaign", "list", "--db", db)
    sh("report", "--campaign", "demo", "--db", db)
    return 0


def _test_codes(db: str) -> set[str]:
    with open_catalog(db) as cat, cat.session() as s:
        return {r.code for r in queries.materials(s, split="test")}


if __name__ == "__main__":
    sys.exit(main())
