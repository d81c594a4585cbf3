"""Run checkpoints, written atomically, read back with every fault named.

Layout of a run directory::

    RUN/checkpoints/step-000500/generator.safetensors      G weights
                               discriminator.safetensors  D weights (absent for L1-only runs)
                               state.safetensors          optimisers, RNG states, counters (train_state)
                               meta.json                  step, model configs, sha256 of the files above
    RUN/checkpoints/LATEST                                name of the newest complete step dir
    RUN/checkpoints/best-000300/generator.safetensors     the model selected on validation (if any)
                               state.safetensors, meta.json  (no discriminator, an empty state)
    RUN/checkpoints/BEST                                  name of the best-* dir

A checkpoint is assembled in a hidden temp directory and renamed into place, then LATEST is
replaced the same way (`umat_al.io.atomic_dir`, `atomic_bytes`, fsync'ed), so a kill at any
moment leaves either the previous checkpoint or the new one, never half of one; files and folders
get the umask's permissions like the rest of a run.  Loading verifies the sha256 of each file.

No file of a checkpoint is unpickled: weights and the training state are safetensors (the state's
non-tensor part is JSON in its metadata, `umat_al.train_state`), since the sha256 in meta.json
guards against damage, not against whoever can write the run's folder.  A checkpoint written by an
older version holds its state in `state.pt`, a pickle: it is refused unread (BadCheckpoint), and
the run trains again (a round does so by itself); its weights still load.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from umat_al import io, train_state
from umat_al.errors import BadCheckpoint
from umat_al.model import Generator

CHECKPOINTS = "checkpoints"
LATEST = "LATEST"
BEST = "BEST"
GENERATOR_FILE = "generator.safetensors"
DISCRIMINATOR_FILE = "discriminator.safetensors"
STATE_FILE = "state.safetensors"
#: Where older versions kept the training state: a pickle (torch.save), never read.
LEGACY_STATE_FILE = "state.pt"
META_FILE = "meta.json"
#: A run directory's record of the codes it trained on and held out (written by umat_al.train).
HELDOUT = "heldout.json"
#: σ_BRDF's calibration on the run's validation materials (umat_al.calibration), when a round wrote it.
CALIBRATION = "calibration.json"


@dataclass(frozen=True)
class Checkpoint:
    """One complete checkpoint directory and its metadata."""

    path: Path
    step: int
    meta: dict[str, Any]

    @property
    def run_dir(self) -> Path:
        return self.path.parent.parent


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _json(obj: Any) -> bytes:
    """JSON as the run's files hold it (sorted keys, one-space indent; paths and such as str)."""
    return json.dumps(obj, indent=1, sort_keys=True, default=str).encode()


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON over `path` atomically and durably (`umat_al.io.atomic_bytes` with fsync)."""
    io.atomic_bytes(path, _json(obj), fsync=True)


def save(run_dir: str | Path, *, step: int, generator: torch.nn.Module,
         discriminator: torch.nn.Module | None, state: dict[str, Any],
         meta: dict[str, Any], keep: int = 2, best: bool = False) -> Checkpoint:
    """Write checkpoint `step` of the run, point LATEST at it, keep the newest `keep`.

    `best=True` writes the validation-selected model instead: `best-<step>`, named by BEST,
    and only the newest one is kept; LATEST and the step dirs are untouched.
    """
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    name = f"{'best' if best else 'step'}-{step:07d}"
    final = root / name
    with io.atomic_dir(final, fsync=True) as tmp:
        files = {GENERATOR_FILE: generator}
        if discriminator is not None:
            files[DISCRIMINATOR_FILE] = discriminator
        for fname, module in files.items():  # through io.atomic for its mode: safetensors makes 0600 files
            tensors = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items()}
            io.atomic(tmp / fname, partial(save_file, tensors))
        io.atomic(tmp / STATE_FILE, partial(train_state.write, state=state))
        digests = {f: sha256_file(tmp / f) for f in [*files, STATE_FILE]}
        full_meta = {**meta, "step": step, "sha256": digests}
        io.atomic_bytes(tmp / META_FILE, _json(full_meta))
        if final.exists():  # a step redone after resuming from an older checkpoint
            shutil.rmtree(final)
    _write_pointer(root, BEST if best else LATEST, name)
    _prune(root, keep=1 if best else keep, current=name, prefix="best" if best else "step")
    return Checkpoint(final, step, full_meta)


def adopt(run_dir: str | Path, ckpt: Checkpoint) -> Checkpoint:
    """Copy another run's checkpoint into `run_dir` and make it LATEST: a warm start's first step."""
    root = Path(run_dir) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / ckpt.path.name
    if not final.exists():
        with io.atomic_dir(final, fsync=True) as tmp:
            shutil.copytree(ckpt.path, tmp, dirs_exist_ok=True)
    _write_pointer(root, LATEST, final.name)
    return Checkpoint(final, ckpt.step, ckpt.meta)


def _write_pointer(root: Path, pointer: str, name: str) -> None:
    """Atomically make the file `pointer` (LATEST or BEST) name the checkpoint dir `name`."""
    io.atomic_bytes(root / pointer, f"{name}\n".encode(), fsync=True)


def _prune(root: Path, *, keep: int, current: str, prefix: str = "step") -> None:
    """Delete older `prefix`-* dirs beyond the newest `keep`, and temp dirs of dead writers."""
    steps = sorted(p for p in root.glob(f"{prefix}-*") if p.is_dir())
    for old in steps[:-keep] if keep > 0 else []:
        if old.name != current:
            shutil.rmtree(old, ignore_errors=True)
    for stale in root.glob(f".{prefix}-*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    for pointer in (LATEST, BEST):
        for stale in root.glob(f".{pointer}.*.tmp"):
            stale.unlink(missing_ok=True)


def find(path: str | Path) -> Checkpoint | None:
    """The checkpoint a run dir's LATEST names (or a step dir itself); None if it has none."""
    path = Path(path)
    if (path / META_FILE).is_file():
        ckpt_dir = path
    else:
        root = path / CHECKPOINTS
        latest = root / LATEST
        if not latest.is_file():
            if not path.is_dir():
                raise BadCheckpoint(f"{path}: no such run directory")
            return None
        ckpt_dir = root / latest.read_text().strip()
        if not (ckpt_dir / META_FILE).is_file():
            raise BadCheckpoint(f"{latest} names {ckpt_dir.name}, which is missing or incomplete")
    try:
        meta = json.loads((ckpt_dir / META_FILE).read_text())
        step = int(meta["step"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise BadCheckpoint(f"{ckpt_dir / META_FILE}: unreadable checkpoint metadata ({e})") from None
    return Checkpoint(ckpt_dir, step, meta)


def find_best(run_dir: str | Path) -> Checkpoint | None:
    """The validation-selected checkpoint BEST names, or None if the run has none."""
    pointer = Path(run_dir) / CHECKPOINTS / BEST
    if not pointer.is_file():
        return None
    best = pointer.parent / pointer.read_text().strip()
    if not (best / META_FILE).is_file():
        raise BadCheckpoint(f"{pointer} names {best.name}, which is missing or incomplete")
    return find(best)


def require(path: str | Path) -> Checkpoint:
    """Like `find`, but a run without any checkpoint raises BadCheckpoint."""
    ckpt = find(path)
    if ckpt is None:
        raise BadCheckpoint(f"{path}: no checkpoint yet ({CHECKPOINTS}/{LATEST} is missing); "
                            f"train first with `umat-al train DATA --out {path}`")
    return ckpt


def _verified(ckpt: Checkpoint, fname: str) -> Path:
    path = ckpt.path / fname
    if not path.is_file():
        raise BadCheckpoint(f"{path}: missing from the checkpoint")
    want = ckpt.meta.get("sha256", {}).get(fname)
    if want is None:
        raise BadCheckpoint(f"{ckpt.path / META_FILE}: no sha256 recorded for {fname}")
    if sha256_file(path) != want:
        raise BadCheckpoint(f"{path}: corrupt (sha256 differs from {META_FILE})")
    return path


def load_weights(module: torch.nn.Module, ckpt: Checkpoint, fname: str) -> torch.nn.Module:
    """Load `fname` of `ckpt` into `module` (strict); any mismatch raises BadCheckpoint."""
    path = _verified(ckpt, fname)
    try:
        tensors = load_file(str(path))
        module.load_state_dict(tensors, strict=True)
    except (RuntimeError, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0][:300]
        raise BadCheckpoint(f"{path}: does not match the model its {META_FILE} describes "
                            f"({first})") from None
    return module


def load_state(ckpt: Checkpoint) -> dict[str, Any]:
    """Optimiser and RNG states saved with the checkpoint (read without unpickling anything)."""
    legacy = ckpt.path / LEGACY_STATE_FILE
    if not (ckpt.path / STATE_FILE).exists() and (legacy.exists() or LEGACY_STATE_FILE in ckpt.meta.get("sha256", {})):
        raise BadCheckpoint(f"{legacy}: a training state in the old pickle format, which is not read (unpickling "
                            f"can run code); train the run again from scratch in a new folder (a round "
                            f"retrains by itself)")
    path = _verified(ckpt, STATE_FILE)
    try:
        return train_state.read(path)
    except train_state.StateFileError as e:
        raise BadCheckpoint(f"{path}: unreadable training state ({e})") from None


def build_generator_from(ckpt: Checkpoint) -> torch.nn.Module:
    """A fresh Generator with the configuration recorded in the checkpoint (untrained)."""
    config = ckpt.meta.get("generator")
    if not isinstance(config, dict):
        raise BadCheckpoint(f"{ckpt.path / META_FILE}: no generator configuration")
    try:
        return Generator(**config)
    except (TypeError, ValueError, KeyError) as e:
        raise BadCheckpoint(f"{ckpt.path / META_FILE}: unknown generator configuration "
                            f"{config} ({e})") from None


def load_generator(run_dir: str | Path) -> torch.nn.Module:
    """The trained generator of a run, in eval mode: the validation-selected one (BEST) where the
    run chose one, else its LATEST checkpoint (or the step dir `run_dir` names)."""
    ckpt = (find_best(run_dir) if not (Path(run_dir) / META_FILE).is_file() else None) or require(run_dir)
    model = load_weights(build_generator_from(ckpt), ckpt, GENERATOR_FILE)
    model.eval()
    model.checkpoint = identity(ckpt)
    return model


def identity(ckpt: Checkpoint) -> dict[str, Any]:
    """What names a trained model in result files: run, step, preset, weights digest."""
    return {"run": str(ckpt.run_dir.resolve()), "checkpoint": ckpt.path.name, "step": ckpt.step,
            "preset": ckpt.meta.get("preset"),
            "generator_sha256": ckpt.meta.get("sha256", {}).get(GENERATOR_FILE)}
