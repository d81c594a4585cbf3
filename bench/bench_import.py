"""Import throughput: scans per second into a fresh catalog, at 256² and 1024².

`.venv/bin/python bench/bench_import.py [--n 40]`

Writes N random 16-bit RGB TIFF scans (1000 PPI) per size into a temp folder, then times
`pipelines.importing.import_scans` (read + validate every file, hash, stage into the store, one
transaction) and, for scale, the read+validate step alone.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from catalog.db import init_catalog
from pipelines.importing import import_scans
from umat_al import io


def run(n: int, size: int, root: Path) -> dict:
    folder = root / f"scans{size}"
    folder.mkdir()
    rng = np.random.default_rng(size)
    for i in range(n):
        io.write_scan(folder / f"b{size}-{i:04d}.tif", rng.random((3, size, size), dtype=np.float32), bits=16)
    files = sorted(folder.iterdir())
    t0 = time.perf_counter()
    for f in files:
        io.read_scan(f)
    read_s = time.perf_counter() - t0
    with init_catalog(str(root / f"bench{size}.db")) as cat:
        t0 = time.perf_counter()
        summary = import_scans(cat, [folder], family="plain")
        import_s = time.perf_counter() - t0
        assert len(summary.added) == n
        t0 = time.perf_counter()
        again = import_scans(cat, [folder], family="plain")
        reimport_s = time.perf_counter() - t0
    assert len(again.present) == n
    mb = sum(f.stat().st_size for f in files) / 1e6
    return {"size": size, "n": n, "MB": mb, "import_s": import_s, "scans_per_s": n / import_s,
            "MB_per_s": mb / import_s, "read_only_s": read_s, "reimport_s": reimport_s}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=40)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = [run(a.n, 256, Path(tmp)), run(max(a.n // 4, 4), 1024, Path(tmp))]
    print("import throughput (read + validate + hash + store + one transaction)")
    print(f"{'size':>6} {'n':>4} {'MB':>7} {'import s':>9} {'scans/s':>8} {'MB/s':>6} {'read-only s':>11} "
          f"{'import/read':>11} {'re-import s':>11}")
    for r in rows:
        print(f"{r['size']:>5}² {r['n']:>4} {r['MB']:>7.1f} {r['import_s']:>9.2f} {r['scans_per_s']:>8.1f} "
              f"{r['MB_per_s']:>6.1f} {r['read_only_s']:>11.2f} {r['import_s'] / r['read_only_s']:>11.2f} "
              f"{r['reimport_s']:>11.2f}")


if __name__ == "__main__":
    main()
