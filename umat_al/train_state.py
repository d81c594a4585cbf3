"""A checkpoint's training state (optimisers, RNG states, counters, histories) as one file that
reading cannot turn into code: a safetensors file whose tensors are the state's tensors and arrays,
and whose metadata holds the rest as JSON.

Nothing here unpickles.  `write` takes the nested state `umat_al.train` keeps — dicts (any keys
among str, int, float, bool, None), lists, tuples, tensors, numpy arrays and scalars, Python
numbers, strings, None — and `read` gives back the same structure, with the same types (an
optimiser's integer keys and tuples, numpy's RNG array and Python's RNG tuple), bit for bit, so
a resumed run matches an uninterrupted one.  A value of any other type is refused at `write`
(TypeError), never stored in a form `read` could not rebuild.  `read` builds only those types:
a crafted file gives at worst wrong numbers or StateFileError, never a call.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file

#: The metadata key holding the JSON structure.
KEY = "umat_al.train_state"
FORMAT = 1

_TAGS = ("$tensor", "$ndarray", "$tuple", "$dict", "$np", "$float")


class StateFileError(ValueError):
    """The file is not a training state this module wrote (or it is damaged)."""


def _encode(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int) and type(value) is int:
        return value
    if type(value) is float:
        return value if math.isfinite(value) else {"$float": repr(value)}
    if isinstance(value, torch.Tensor):
        name = f"t{len(tensors)}"
        tensors[name] = value.detach().cpu().clone().contiguous()  # own storage: safetensors refuses shared ones
        return {"$tensor": name}
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise TypeError(f"an object array ({value.dtype}) cannot be stored in a training state")
        name = f"t{len(tensors)}"
        tensors[name] = torch.from_numpy(np.ascontiguousarray(value).copy())
        return {"$ndarray": name, "dtype": value.dtype.str}
    if isinstance(value, np.generic) and not isinstance(value, (np.object_, np.void)):
        return {"$np": value.dtype.str, "value": _encode(value.item(), tensors)}
    if type(value) is tuple:
        return {"$tuple": [_encode(v, tensors) for v in value]}
    if type(value) is list:
        return [_encode(v, tensors) for v in value]
    if type(value) is dict:
        if all(type(k) is str and not k.startswith("$") for k in value):
            return {k: _encode(v, tensors) for k, v in value.items()}
        return {"$dict": [[_encode(k, tensors), _encode(v, tensors)] for k, v in value.items()]}
    raise TypeError(f"a {type(value).__name__} cannot be stored in a training state")


def write(path: str | Path, state: dict[str, Any]) -> None:
    """Write `state` to `path` (a plain write: callers make it atomic)."""
    tensors: dict[str, torch.Tensor] = {}
    structure = _encode(state, tensors)
    save_file(tensors, str(path), metadata={KEY: json.dumps({"format": FORMAT, "state": structure})})


def _decode(value: Any, tensors: dict[str, torch.Tensor]) -> Any:
    if isinstance(value, list):
        return [_decode(v, tensors) for v in value]
    if not isinstance(value, dict):
        return value
    tag = next((t for t in _TAGS if t in value), None)
    if tag is None:
        return {k: _decode(v, tensors) for k, v in value.items()}
    body = value[tag]
    if tag in ("$tensor", "$ndarray"):
        if not isinstance(body, str) or body not in tensors:
            raise StateFileError(f"names a tensor {body!r} it does not hold")
        if tag == "$tensor":
            return tensors[body]
        return tensors[body].numpy().astype(_dtype(value.get("dtype")), copy=False)
    if tag == "$tuple":
        return tuple(_decode(v, tensors) for v in _list(body, tag))
    if tag == "$dict":
        pairs = [_list(p, tag) for p in _list(body, tag)]
        if any(len(p) != 2 for p in pairs):
            raise StateFileError("holds a $dict entry that is not a [key, value] pair")
        return {_decode(k, tensors): _decode(v, tensors) for k, v in pairs}
    if tag == "$float":
        if body not in ("nan", "inf", "-inf"):
            raise StateFileError(f"holds an unknown float {body!r}")
        return float(body)
    return _dtype(body).type(_decode(value.get("value"), tensors))  # "$np": a numpy scalar


def _dtype(name: Any) -> np.dtype:
    dtype = np.dtype(str(name))
    if dtype.hasobject or dtype.kind == "V":
        raise StateFileError(f"holds a value of numpy type {dtype}, which a training state never has")
    return dtype


def _list(value: Any, tag: str) -> list:
    if not isinstance(value, list):
        raise StateFileError(f"holds a {tag} that is not a list")
    return value


def read(path: str | Path) -> dict[str, Any]:
    """The state `write` stored at `path`; StateFileError if the file is not one."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except Exception as e:  # safetensors raises its own SafetensorError, OSError, ValueError
        raise StateFileError(f"not a safetensors file ({type(e).__name__}: {str(e)[:200]})") from None
    if KEY not in meta:
        raise StateFileError("a safetensors file without a training state in its metadata")
    try:
        doc = json.loads(meta[KEY])
        if doc.get("format") != FORMAT:
            raise StateFileError(f"training state format {doc.get('format')!r}, this version reads {FORMAT}")
        state = _decode(doc["state"], tensors)
    except StateFileError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError, RecursionError) as e:
        raise StateFileError(f"a damaged training state ({type(e).__name__}: {str(e)[:200]})") from None
    if not isinstance(state, dict):
        raise StateFileError("a training state that is not a mapping")
    return state
