"""Training data on disk and in batches: memory-mapped TensorDicts with a manifest, and torchrl
replay buffers that deal them out in seeded minibatches.

A dataset folder holds the TensorDict's memory-mapped tensors (``td/``) and ``manifest.json``
(what the data came from). It is written to a temporary folder and renamed into place, so a
crash never leaves a half-written dataset under the final name.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from corevla.durable import write_dir_atomic
from corevla.errors import IntegrityError

MANIFEST = "manifest.json"


def save_dataset(directory: Path, data: TensorDict, manifest: dict[str, Any]) -> Path:
    """Write ``data`` (memory-mapped) and ``manifest`` to ``directory`` atomically; replaces it."""

    def fill(tmp: Path) -> None:
        data.memmap_(str(tmp / "td"))
        doc = {**manifest, "size": int(data.batch_size[0]) if data.batch_dims else 0, "written_at": time.time()}
        (tmp / MANIFEST).write_text(json.dumps(doc, indent=1))

    return write_dir_atomic(directory, fill, replace=True)


def load_dataset(directory: Path) -> tuple[TensorDict, dict[str, Any]]:
    """The TensorDict (in memory) and the manifest of a dataset folder; an :class:`IntegrityError`
    when it is missing, partial or unreadable."""
    directory = Path(directory)
    mpath = directory / MANIFEST
    if not mpath.is_file():
        raise IntegrityError(f"{directory}: not a dataset folder (no {MANIFEST})")
    try:
        manifest = json.loads(mpath.read_text())
        data = TensorDict.load_memmap(str(directory / "td")).to_tensordict()
    except (OSError, ValueError, RuntimeError, KeyError) as exc:
        raise IntegrityError(f"{directory}: unreadable dataset ({exc})") from exc
    if manifest.get("size") is not None and data.batch_dims and int(data.batch_size[0]) != int(manifest["size"]):
        raise IntegrityError(f"{directory}: manifest says {manifest['size']} rows, the tensors hold {data.batch_size[0]}")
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
