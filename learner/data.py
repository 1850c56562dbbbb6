"""Training data on disk and in batches: memory-mapped TensorDicts with a manifest, and torchrl
replay buffers that deal them out in seeded minibatches.

A dataset folder holds the TensorDict's memory-mapped tensors (``td/``) and ``manifest.json``
(what the data came from). It is written to a temporary folder and renamed into place, so a
crash never leaves a half-written dataset under the final name.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from corevla.durable import fsync_dir
from corevla.errors import CorevlaError

MANIFEST = "manifest.json"


class DataError(CorevlaError):
    """A dataset folder that is missing, partial or does not hold what it should."""

    exit_code = 2


def save_dataset(directory: Path, data: TensorDict, manifest: dict[str, Any]) -> Path:
    """Write ``data`` (memory-mapped) and ``manifest`` to ``directory`` atomically; replaces it."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.with_name(f".{directory.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    data.memmap_(str(tmp / "td"))
    doc = {**manifest, "size": int(data.batch_size[0]) if data.batch_dims else 0, "written_at": time.time()}
    (tmp / MANIFEST).write_text(json.dumps(doc, indent=1))
    for f in tmp.rglob("*"):
        if f.is_file():
            with open(f, "rb+") as fh:
                os.fsync(fh.fileno())
    old = directory.with_name(f".{directory.name}.old-{os.getpid()}")
    if directory.exists():
        directory.rename(old)
    tmp.rename(directory)
    fsync_dir(directory.parent)
    shutil.rmtree(old, ignore_errors=True)
    return directory


def load_dataset(directory: Path) -> tuple[TensorDict, dict[str, Any]]:
    """The TensorDict (in memory) and the manifest of a dataset folder."""
    directory = Path(directory)
    mpath = directory / MANIFEST
    if not mpath.is_file():
        raise DataError(f"{directory}: not a dataset folder (no {MANIFEST})")
    try:
        manifest = json.loads(mpath.read_text())
        data = TensorDict.load_memmap(str(directory / "td")).to_tensordict()
    except (OSError, ValueError, RuntimeError, KeyError) as exc:
        raise DataError(f"{directory}: unreadable dataset ({exc})") from exc
    if manifest.get("size") is not None and data.batch_dims and int(data.batch_size[0]) != int(manifest["size"]):
        raise DataError(f"{directory}: manifest says {manifest['size']} rows, the tensors hold {data.batch_size[0]}")
    return data, manifest


def replay_buffer(data: TensorDict, batch_size: int, scratch_dir: Path | None = None):
    """A torchrl ``TensorDictReplayBuffer`` over ``data`` that yields each row once per pass
    (``for batch in rb``), in an order drawn from torch's global RNG (seed it for determinism).
    With ``scratch_dir`` the storage is memory-mapped there."""
    from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # it logs every storage it initialises
    n = int(data.batch_size[0])
    storage = LazyMemmapStorage(n, scratch_dir=str(scratch_dir)) if scratch_dir else LazyTensorStorage(n)
    rb = TensorDictReplayBuffer(storage=storage, sampler=SamplerWithoutReplacement(drop_last=False),
                                batch_size=min(batch_size, n))
    rb.extend(data)
    return rb


def seeded(seed: int) -> None:
    """Seed every RNG a training run draws from."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
