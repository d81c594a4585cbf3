"""No file of a checkpoint is unpickled (issue 23, security 1): the training state is safetensors +
JSON, a pickle put in its place (the old `state.pt` or the new file) never runs, and the state
comes back with every type a resume needs."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from umat_al import checkpoint, train_state
from umat_al.data import read_library
from umat_al.errors import BadCheckpoint
from umat_al.train import TrainConfig, train

FAST = dict(preset="tiny", batch=2, patch=32, log_every=2, ckpt_every=2, val_every=100, adversarial=False)


class Payload:
    """What the issue's attacker puts in the runs folder: unpickling it runs a shell command."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def payload_bytes(marker: Path) -> bytes:
    data = pickle.dumps({"opt_g": Payload(marker)})
    assert not marker.exists()
    return data


def swap_state(ckpt_dir: Path, name: str, data: bytes) -> Path:
    """Put `data` in the checkpoint as `name` in place of its state, its sha256 in meta.json."""
    for old in (checkpoint.STATE_FILE, checkpoint.LEGACY_STATE_FILE):
        (ckpt_dir / old).unlink(missing_ok=True)
    (ckpt_dir / name).write_bytes(data)
    meta_file = ckpt_dir / checkpoint.META_FILE
    meta = json.loads(meta_file.read_text())
    for old in (checkpoint.STATE_FILE, checkpoint.LEGACY_STATE_FILE):
        meta["sha256"].pop(old, None)
    meta["sha256"][name] = hashlib.sha256(data).hexdigest()
    meta_file.write_text(json.dumps(meta))
    return ckpt_dir / name


@pytest.fixture(scope="module")
def pairs(synth_library):
    return read_library(synth_library(n=14, size=64, seed=0))


@pytest.fixture
def run(tmp_path, pairs) -> Path:
    out = tmp_path / "run"
    train(pairs, out, TrainConfig(steps=2, **FAST), progress=False)
    return out


@pytest.mark.parametrize("name", ["state.pt", "state.safetensors"])
def test_a_pickled_state_never_runs_on_resume(tmp_path, pairs, run, name):
    marker = tmp_path / "PAYLOAD-RAN"
    swapped = swap_state(checkpoint.require(run).path, name, payload_bytes(marker))
    with pytest.raises(BadCheckpoint) as e:
        train(pairs, run, TrainConfig(steps=4, **FAST), resume=True, progress=False)
    assert not marker.exists(), "the pickle's payload ran"
    msg = str(e.value)
    assert msg.startswith(f"{swapped}: ") and "\n" not in msg
    assert ("old pickle format" in msg and "train the run again" in msg) if name == "state.pt" \
        else "unreadable training state" in msg


def test_a_checkpoint_holds_no_pickle(run):
    ckpt = checkpoint.require(run)
    assert not (ckpt.path / checkpoint.LEGACY_STATE_FILE).exists()
    assert set(ckpt.meta["sha256"]) == {checkpoint.GENERATOR_FILE, checkpoint.STATE_FILE}
    state = checkpoint.load_state(ckpt)
    assert set(state) >= {"opt_g", "rng", "history", "stale", "stopped"}
    assert all(isinstance(k, int) for k in state["opt_g"]["state"])  # the optimiser finds its parameters


def test_the_state_comes_back_with_its_types_bit_for_bit(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), betas=(0.5, 0.999))
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    state = {"opt": opt.state_dict(), "torch": torch.get_rng_state(), "numpy": np.random.get_state(),
             "python": random.getstate(), "gen": torch.Generator().manual_seed(7).get_state(),
             "history": [{"step": 1, "l1": 0.25, "nan": float("nan")}], "best": None, "stopped": False,
             "scalar": np.float32(1.5), "odd keys": {"$tensor": 1, 2: "two", (3, 4): None}}
    train_state.write(tmp_path / "s", state)
    back = train_state.read(tmp_path / "s")

    def same(a, b) -> bool:
        if isinstance(a, torch.Tensor):
            return type(b) is torch.Tensor and a.dtype == b.dtype and torch.equal(a, b)
        if isinstance(a, np.ndarray):
            return type(b) is np.ndarray and a.dtype == b.dtype and np.array_equal(a, b)
        if isinstance(a, dict):
            return type(b) is dict and list(a) == list(b) and all(same(a[k], b[k]) for k in a)
        if isinstance(a, (list, tuple)):
            return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
        if isinstance(a, float) and a != a:
            return b != b
        return type(a) is type(b) and a == b

    assert same(state, back)
    with pytest.raises(TypeError, match="Payload cannot be stored"):
        train_state.write(tmp_path / "bad", {"x": Payload(tmp_path / "m")})


def test_a_crafted_state_file_is_refused_not_obeyed(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "crafted"
    doc = {"format": 1, "state": {"x": {"$tensor": "missing"}}}
    save_file({}, str(path), metadata={train_state.KEY: json.dumps(doc)})
    with pytest.raises(train_state.StateFileError, match="does not hold"):
        train_state.read(path)
    doc["state"] = {"x": {"$np": "O", "value": 1}}
    save_file({}, str(path), metadata={train_state.KEY: json.dumps(doc)})
    with pytest.raises(train_state.StateFileError, match="numpy type object"):
        train_state.read(path)
