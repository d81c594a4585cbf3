"""Training data: (scan, maps) pairs, loaded once and cached, and random patches from them.

A pair comes from a library folder (``manifest.csv`` with ``code,family,scan,maps``, paths
relative to the manifest, as ``umat-al synth`` writes it) or from an explicit list of
``(scan_path, maps_path)``.  Images are read with `umat_al.io` and `umat_al.mapio`, checked (same size, valid maps)
and kept in memory as float32 arrays: scan (3,H,W) linear RGB, maps (5,H,W) in
`umat_al.maps.CHANNELS` order.

Held-out codes are chosen per family by a seeded hash of the code, so the split depends only
on (codes, families, fraction, seed) and never on file order.
"""

from __future__ import annotations

import csv
import hashlib
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from itertools import zip_longest
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from umat_al import io, mapio
from umat_al.errors import BadManifest, UmatError
from umat_al.manifest import check_columns

MANIFEST = "manifest.csv"
MANIFEST_COLUMNS = ("code", "family", "scan", "maps")


@dataclass(frozen=True)
class Pair:
    """One material: its code, family and the files of its scan and measured maps."""

    code: str
    family: str
    scan: Path
    maps: Path


def read_library(folder: str | Path) -> list[Pair]:
    """The pairs listed in ``folder/manifest.csv`` (or a manifest path), in file order."""
    path = Path(folder)
    manifest = path / MANIFEST if path.is_dir() else path
    if not manifest.is_file():
        raise BadManifest(f"{manifest}: no such file; a library folder holds {MANIFEST} "
                          f"(make one with `umat-al synth --out DIR`)")
    with manifest.open(newline="") as f:
        reader = csv.DictReader(f)
        check_columns(manifest, reader.fieldnames)
        missing = [c for c in MANIFEST_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise BadManifest(f"{manifest}: header {reader.fieldnames} lacks {missing}; "
                              f"expected {','.join(MANIFEST_COLUMNS)}")
        pairs, seen = [], set()
        for line, row in enumerate(reader, start=2):
            code = (row["code"] or "").strip()
            if not code or not row["scan"] or not row["maps"]:
                raise BadManifest(f"{manifest}:{line}: empty code, scan or maps")
            if code in seen:
                raise BadManifest(f"{manifest}:{line}: code {code!r} appears twice")
            seen.add(code)
            pairs.append(Pair(code, (row["family"] or "").strip(),
                              manifest.parent / row["scan"], manifest.parent / row["maps"]))
    if not pairs:
        raise BadManifest(f"{manifest}: no materials listed")
    return pairs


def pairs_from_paths(items: Iterable[tuple[str | Path, str | Path]]) -> list[Pair]:
    """Pairs from explicit ``(scan_path, maps_path)``; the code is the scan's file stem."""
    pairs = [Pair(Path(s).stem, "", Path(s), Path(m)) for s, m in items]
    codes = [p.code for p in pairs]
    dupes = sorted({c for c in codes if codes.count(c) > 1})
    if dupes:
        raise UmatError(f"scan file stems must be unique to name materials; repeated: {dupes}")
    return pairs


def _hash_key(code: str, seed: int) -> str:
    return hashlib.sha256(f"{seed}:{code}".encode()).hexdigest()


def holdout_split(pairs: Sequence[Pair], *, fraction: float = 0.1,
                  seed: int = 0) -> tuple[list[Pair], list[Pair]]:
    """(train, held_out): per family, the round(fraction·n) codes with the smallest seeded hash.

    A family never loses all its members to the held-out side (a family of one trains).
    Both lists keep the input order.
    """
    if not 0.0 <= fraction < 1.0:
        raise UmatError(f"hold-out fraction {fraction} must be in [0, 1)")
    by_family: dict[str, list[Pair]] = defaultdict(list)
    for p in pairs:
        by_family[p.family].append(p)
    held: set[str] = set()
    for members in by_family.values():
        k = min(math.floor(fraction * len(members) + 0.5), len(members) - 1)
        ranked = sorted(members, key=lambda p: _hash_key(p.code, seed))
        held.update(p.code for p in ranked[:k])
    return [p for p in pairs if p.code not in held], [p for p in pairs if p.code in held]


def validation_split(pairs: Sequence[Pair], count: int, *, seed: int = 0) -> tuple[list[Pair], list[Pair]]:
    """(fit, val): `count` of the pairs carved out for model selection, spread over families.

    Families take turns, largest first (ties by name), each giving its member with the smallest
    seeded hash; a family gives its last member only once no family has two left, so every
    family keeps one to train on while it can.  At least one pair is always left to fit: a larger
    `count` raises UmatError.  Both lists keep the input order, and the split depends only on
    (codes, families, count, seed).
    """
    if not 0 <= count < len(pairs):
        raise UmatError(f"a validation carve-out of {count} materials does not fit {len(pairs)} measured ones "
                        f"(at least one must be left to train on); measure more, or lower val_fraction / "
                        f"val_min (val_fraction=0 trains without one)")
    by_family: dict[str, list[Pair]] = defaultdict(list)
    for p in pairs:
        by_family[p.family].append(p)
    ranked = [sorted(m, key=lambda p: _hash_key(p.code, seed))
              for _, m in sorted(by_family.items(), key=lambda kv: (-len(kv[1]), kv[0]))]
    spare = [p for turn in zip_longest(*(q[:-1] for q in ranked)) for p in turn if p is not None]
    held = {p.code for p in (spare + [q[-1] for q in ranked])[:count]}
    return [p for p in pairs if p.code not in held], [p for p in pairs if p.code in held]


def load_pair(pair: Pair) -> tuple[np.ndarray, np.ndarray, float | None]:
    """(scan (3,H,W), maps (5,H,W), ppi) as float32, checked and with unit normals."""
    scan = io.read_scan(pair.scan)
    stack = mapio.read_maps(pair.maps)
    mapio.check_same_size(scan, stack, source=f"{pair.code} ({pair.scan.name}, {pair.maps.name})")
    stack = stack.validate(str(pair.maps)).normalised()
    rgb = np.ascontiguousarray(scan.rgb, dtype=np.float32)
    return rgb, np.ascontiguousarray(stack.to_array()), scan.ppi


def _wrap_to(scan: np.ndarray, maps: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """Scan and maps padded at the bottom and right to at least side×side by repeating the image
    (a cloth's texture goes on; mirroring would turn the normals' x/y)."""
    h, w = scan.shape[1:]
    if h >= side and w >= side:
        return scan, maps
    pad = ((0, 0), (0, max(0, side - h)), (0, max(0, side - w)))
    return np.pad(scan, pad, mode="wrap"), np.pad(maps, pad, mode="wrap")


class PairDataset:
    """Pairs loaded on first use and cached; random patches for training."""

    def __init__(self, pairs: Sequence[Pair], *, cache: bool = True):
        if not pairs:
            raise UmatError("no training materials: the pair list is empty")
        self.pairs = list(pairs)
        self.cache = cache
        self._loaded: dict[int, tuple[np.ndarray, np.ndarray, float | None]] = {}

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(scan (3,H,W), maps (5,H,W)) of pair i."""
        scan, maps, _ = self._get(i)
        return scan, maps

    def ppi(self, i: int) -> float | None:
        return self._get(i)[2]

    def _get(self, i: int) -> tuple[np.ndarray, np.ndarray, float | None]:
        if i in self._loaded:
            return self._loaded[i]
        item = load_pair(self.pairs[i])
        if self.cache:
            self._loaded[i] = item
        return item

    def crop_side(self, patch: int) -> int:
        """The side of the training crops: `patch`, or the largest pair's shorter side where every
        pair is smaller (a crop larger than every image would only be padding).  Never the smallest
        pair's: one odd scan must not shrink every material's crop (loads every pair)."""
        return min(patch, max(min(self[i][0].shape[1:]) for i in range(len(self))))

    def smaller_than(self, patch: int) -> list[str]:
        """'CODE (WxH)' of each pair with a side shorter than `patch`: the pairs whose crops are
        filled out (`sample` pads them, `umat_al.augment.Augment` enlarges them)."""
        small = []
        for i, pair in enumerate(self.pairs):
            h, w = self[i][0].shape[1:]
            if min(h, w) < patch:
                small.append(f"{pair.code} ({w}x{h})")
        return small

    def draw(self, batch: int, *, generator: torch.Generator) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """B whole pairs drawn with replacement, as (scan, maps) tensors sharing the cached memory."""
        idx = torch.randint(len(self), (batch,), generator=generator).tolist()
        return [tuple(torch.from_numpy(a) for a in self[i]) for i in idx]

    def sample(self, batch: int, patch: int, *,
               generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(x (B,3,P,P), y (B,5,P,P)): B pairs drawn with replacement, one random crop each.

        Every random number comes from `generator`, so the same generator state gives the same
        batch.  An image with a side shorter than P is padded to it by repeating itself (`_wrap_to`).
        """
        idx = torch.randint(len(self), (batch,), generator=generator).tolist()
        xs, ys = [], []
        for i in idx:
            scan, maps = _wrap_to(*self[i], patch)
            h, w = scan.shape[1:]
            top = int(torch.randint(h - patch + 1, (1,), generator=generator))
            left = int(torch.randint(w - patch + 1, (1,), generator=generator))
            xs.append(torch.from_numpy(scan[:, top:top + patch, left:left + patch]))
            ys.append(torch.from_numpy(maps[:, top:top + patch, left:left + patch]))
        return torch.stack(xs), torch.stack(ys)
