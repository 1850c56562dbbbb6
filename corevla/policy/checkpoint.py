"""Self-describing, integrity-checked policy checkpoints.

A checkpoint is a directory holding ``weights.safetensors`` and a ``policy.json``
sidecar::

    {"format": "corevla.policy/1",
     "spec": <PolicySpec.model_dump(mode="json")>,
     "sha256": {"weights.safetensors": "<hex>"},
     "metadata": {...free JSON...}}

Weights are only ever read through safetensors (never pickle), and only after
their SHA-256 matches the sidecar.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import pydantic
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from corevla.durable import write_dir_atomic
from corevla.errors import BadInputError, CorevlaError, IntegrityError
from corevla.policy.network import EgoAttentionPolicy, PolicySpec, build_policy

log = logging.getLogger(__name__)

__all__ = [
    "FORMAT",
    "WEIGHTS_FILE",
    "SIDECAR_FILE",
    "file_sha256",
    "save_checkpoint",
    "load_checkpoint",
    "net_from_bytes",
    "read_sidecar",
    "sidecar_document",
    "weights_bytes",
]

FORMAT = "corevla.policy/1"
WEIGHTS_FILE = "weights.safetensors"
SIDECAR_FILE = "policy.json"
MAX_SIDECAR_BYTES = 1 << 20  # a policy.json beyond this is refused before it is read
MAX_WEIGHTS_BYTES = 2 << 30  # weights beyond this are refused before they are read (the registry's upload limit)
MAX_SAFETENSORS_HEADER_BYTES = 1 << 20  # the JSON header of the weights (a policy's is a few KiB)


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 digest of the file at ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(
    directory: str | os.PathLike[str],
    net: EgoAttentionPolicy,
    *,
    metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> Path:
    """Atomically write ``net`` (weights + spec + metadata) into ``directory``.

    Files are written to a temporary sibling directory, fsynced, then renamed into place,
    so readers never observe a half-written checkpoint.

    Args:
        directory: target checkpoint directory (created; its parent is created if needed).
        net: the policy to save.
        metadata: free JSON-serialisable metadata stored in the sidecar.
        overwrite: replace an existing non-empty directory instead of refusing.
    Returns:
        the checkpoint directory path.
    """
    target = Path(directory)
    if target.exists() and not target.is_dir():
        raise BadInputError(f"{target}: exists and is not a directory")
    if target.is_dir() and any(target.iterdir()) and not overwrite:
        raise BadInputError(f"{target}: directory exists and is not empty (pass overwrite=True)")
    metadata = dict(metadata or {})
    weights = weights_bytes(net)
    sidecar = sidecar_document(net.spec, hashlib.sha256(weights).hexdigest(), metadata)
    try:
        sidecar_bytes = json.dumps(sidecar, indent=2, sort_keys=True, allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise BadInputError(f"{target}: metadata/spec is not JSON-serialisable: {exc}") from exc

    def fill(tmp: Path) -> None:
        (tmp / WEIGHTS_FILE).write_bytes(weights)
        (tmp / SIDECAR_FILE).write_bytes(sidecar_bytes)

    try:
        write_dir_atomic(target, fill, replace=True)
    except OSError as exc:
        raise CorevlaError(f"{target}: failed to write checkpoint: {exc}") from exc
    log.info("saved checkpoint %s (sha256 %s)", target, sidecar["sha256"][WEIGHTS_FILE][:12])
    return target


def read_sidecar(sidecar: Path) -> dict[str, Any]:
    try:
        size = sidecar.stat().st_size
        if size > MAX_SIDECAR_BYTES:
            raise IntegrityError(f"{sidecar}: sidecar of {size} bytes is over the {MAX_SIDECAR_BYTES}-byte limit")
        raw = sidecar.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise IntegrityError(f"{sidecar}: missing checkpoint sidecar {SIDECAR_FILE}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise IntegrityError(f"{sidecar}: cannot read sidecar: {exc}") from exc
    try:
        doc = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise IntegrityError(f"{sidecar}: invalid JSON: {exc}") from exc
    except RecursionError:  # the C parser refuses, cleanly, beyond the interpreter's recursion limit
        raise IntegrityError(f"{sidecar}: JSON nested too deeply to parse") from None
    if not isinstance(doc, dict):
        raise IntegrityError(f"{sidecar}: expected a JSON object, found {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise IntegrityError(
            f"{sidecar}: unknown format {doc.get('format')!r}; expected {FORMAT!r}"
        )
    for key, typ in (("spec", dict), ("sha256", dict)):
        if not isinstance(doc.get(key), typ):
            raise IntegrityError(f"{sidecar}: field {key!r} missing or not a JSON object")
    if not isinstance(doc["sha256"].get(WEIGHTS_FILE), str):
        raise IntegrityError(f"{sidecar}: sha256 entry for {WEIGHTS_FILE!r} missing")
    meta = doc.get("metadata", {})
    if not isinstance(meta, dict):
        raise IntegrityError(f"{sidecar}: field 'metadata' must be a JSON object")
    return doc


def sidecar_document(spec: PolicySpec, weights_sha256: str, metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``policy.json`` document of a checkpoint whose weights hash to ``weights_sha256``."""
    return {"format": FORMAT, "spec": spec.model_dump(mode="json"), "sha256": {WEIGHTS_FILE: weights_sha256},
            "metadata": dict(metadata or {})}


def weights_bytes(net: EgoAttentionPolicy) -> bytes:
    """The network's weights as safetensors bytes (CPU, contiguous)."""
    return st_save({k: v.detach().to("cpu").contiguous().clone() for k, v in net.state_dict().items()})


def net_from_bytes(spec: PolicySpec, data: bytes, expected_sha256: str, *, where: str = "weights") -> EgoAttentionPolicy:
    """Verify ``data`` against ``expected_sha256``, then build the spec's network from it (eval mode, CPU).

    The hash is checked before anything is deserialised; safetensors never runs code.

    Raises:
        IntegrityError: a hash mismatch, unparsable safetensors, or tensors that do not fit the spec.
    """
    expected = expected_sha256.lower()
    found = hashlib.sha256(data).hexdigest()
    if found != expected:
        raise IntegrityError(f"{where}: SHA-256 mismatch: expected {expected}, found {found}", where, expected, found)
    _check_safetensors_header(data, where)
    try:
        tensors = st_load(data)  # hashed bytes are exactly the ones deserialised
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise IntegrityError(f"{where}: cannot parse safetensors: {exc}") from exc
    net = build_policy(spec)
    reference = net.state_dict()
    missing = sorted(set(reference) - set(tensors))
    unexpected = sorted(set(tensors) - set(reference))
    bad_shapes = [
        f"{k}: expected {tuple(reference[k].shape)}, found {tuple(tensors[k].shape)}"
        for k in sorted(set(reference) & set(tensors))
        if tuple(reference[k].shape) != tuple(tensors[k].shape)
    ]
    if missing or unexpected or bad_shapes:
        parts = []
        if missing:
            parts.append(f"missing tensors {missing}")
        if unexpected:
            parts.append(f"unexpected tensors {unexpected}")
        if bad_shapes:
            parts.append("shape mismatches [" + "; ".join(bad_shapes) + "]")
        raise IntegrityError(f"{where}: weights do not match the spec's network: " + ", ".join(parts))
    net.load_state_dict(tensors, strict=True)
    net.eval()
    return net


def _check_safetensors_header(data: bytes, where: str) -> None:
    """Refuse weights whose safetensors header (8-byte little-endian length, then JSON) is
    missing, truncated or over :data:`MAX_SAFETENSORS_HEADER_BYTES`, before safetensors parses it."""
    if len(data) < 8:
        raise IntegrityError(f"{where}: {len(data)} bytes is too short for safetensors (an 8-byte header length first)")
    n = int.from_bytes(data[:8], "little")
    if n > MAX_SAFETENSORS_HEADER_BYTES:
        raise IntegrityError(f"{where}: the safetensors header declares {n} bytes; the limit is "
                             f"{MAX_SAFETENSORS_HEADER_BYTES}")
    if 8 + n > len(data):
        raise IntegrityError(f"{where}: the safetensors header declares {n} bytes but only {len(data) - 8} follow")


def load_checkpoint(
    path: str | os.PathLike[str], *, device: str | torch.device = "cpu"
) -> tuple[EgoAttentionPolicy, dict[str, Any]]:
    """Load and verify a checkpoint.

    Args:
        path: the checkpoint directory or its ``policy.json``.
        device: device to place the network on.
    Returns:
        (net in eval mode, sidecar metadata dict).
    Raises:
        IntegrityError: missing files, bad JSON, unknown format, invalid spec, hash
            mismatch, or weights that do not fit the spec's network.
    """
    p = Path(path)
    if p.is_dir():
        directory, sidecar = p, p / SIDECAR_FILE
    elif p.name == SIDECAR_FILE or p.suffix == ".json":
        directory, sidecar = p.parent, p
    else:
        raise IntegrityError(f"{p}: not a checkpoint directory or {SIDECAR_FILE} file")
    if not directory.is_dir():
        raise IntegrityError(f"{directory}: checkpoint directory does not exist")
    doc = read_sidecar(sidecar)

    try:
        spec = PolicySpec.model_validate(doc["spec"])
    except pydantic.ValidationError as exc:
        raise IntegrityError(f"{sidecar}: invalid policy spec: {exc}") from exc

    wpath = directory / WEIGHTS_FILE
    try:
        size = wpath.stat().st_size
        if size > MAX_WEIGHTS_BYTES:
            raise IntegrityError(f"{wpath}: weights of {size} bytes are over the {MAX_WEIGHTS_BYTES}-byte limit")
        data = wpath.read_bytes()
    except FileNotFoundError as exc:
        raise IntegrityError(f"{wpath}: missing weights file {WEIGHTS_FILE}") from exc
    except OSError as exc:
        raise IntegrityError(f"{wpath}: cannot read weights: {exc}") from exc
    net = net_from_bytes(spec, data, doc["sha256"][WEIGHTS_FILE], where=str(wpath))
    net.to(device)
    found = hashlib.sha256(data).hexdigest()
    log.info("loaded checkpoint %s (sha256 %s)", directory, found[:12])
    return net, dict(doc.get("metadata", {}))
