"""The numerics every machine shares: which CPU kernels torch runs and how many threads a fit uses.

The same seed and data give the same weights only where the floating-point sums are done in the
same order. On a CPU, two things change that order between machines:

- the kernels ATen picks for the CPU: AVX-512 ones where the CPU has it, AVX2 ones elsewhere.
  The two round differently, and a pre-stage fitted with one drives differently from one fitted
  with the other (closed-loop DAgger rounds amplify the last bit). :func:`pin_cpu_kernels`,
  run when ``corevla`` is imported, asks torch (and MKL, for its matrix products) for the AVX2
  kernels on x86-64 (every x86-64 CPU of the last decade has them), unless
  ``ATEN_CPU_CAPABILITY`` (``MKL_ENABLE_INSTRUCTIONS``) is set already;
- the threads of a fit: BLAS splits a product's sums across them. The pre-stage and the
  learner's rounds fit on ``learner.threads`` threads (:func:`fit_threads`), not one per core.

A version records both (:func:`record`).

Other architectures (aarch64) have kernels of their own: their weights agree with each other,
not with x86-64's. A GPU fit is reproducible on one device at most.
"""

from __future__ import annotations

import logging
import os
import platform
from contextlib import contextmanager
from typing import Iterator

log = logging.getLogger(__name__)

#: torch's environment variable that caps the CPU kernels ATen dispatches to.
CAPABILITY_ENV = "ATEN_CPU_CAPABILITY"
#: MKL's variable that caps the instructions of its kernels (torch's matrix products on x86-64).
MKL_ENV = "MKL_ENABLE_INSTRUCTIONS"
#: what :func:`pin_cpu_kernels` asks for on x86-64, and what torch reports for it.
PINNED_CAPABILITY = "avx2"


def x86_64() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64")


def pin_cpu_kernels() -> None:
    """Ask torch and MKL for the AVX2 kernels on x86-64 (inherited by the processes this one starts).

    Takes effect where torch has run no kernel yet in this process (importing it runs none);
    an explicit ``ATEN_CPU_CAPABILITY`` or ``MKL_ENABLE_INSTRUCTIONS`` is left as it is.
    """
    if x86_64():
        os.environ.setdefault(CAPABILITY_ENV, PINNED_CAPABILITY)
        os.environ.setdefault(MKL_ENV, "AVX2")  # MKL's products too (it would take AVX-512 on CPUs that have it)


def cpu_capability() -> str:
    """The kernels torch dispatches to in this process (``AVX2``, ``AVX512``, ``DEFAULT`` …)."""
    import torch

    return str(torch.backends.cpu.get_cpu_capability())


def check_cpu_kernels() -> str:
    """The capability in use; a warning when it is not the pinned one on x86-64 (torch ran before
    ``corevla`` was imported, or ``ATEN_CPU_CAPABILITY`` says otherwise): weights fitted here then
    differ from other machines'."""
    cap = cpu_capability()
    if x86_64() and cap.lower() != PINNED_CAPABILITY:
        asked = os.environ.get(CAPABILITY_ENV)
        why = (f"{CAPABILITY_ENV}={asked}" if asked and asked.lower() != PINNED_CAPABILITY
               else "torch ran a kernel before corevla was imported")
        log.warning("torch runs %s CPU kernels, not %s (%s): a fit here gives other weights than on other "
                    "machines; import corevla before torch runs anything, or set %s=%s", cap, PINNED_CAPABILITY.upper(),
                    why, CAPABILITY_ENV, PINNED_CAPABILITY)
    return cap


def record(threads: int) -> dict:
    """What a version records beside its weights: the kernels and the threads they were fitted with."""
    return {"threads": threads, "cpu_kernels": cpu_capability()}


@contextmanager
def fit_threads(threads: int) -> Iterator[None]:
    """Run the body on ``threads`` torch threads (restored after), warning first when the
    kernels are not the pinned ones (:func:`check_cpu_kernels`)."""
    import torch

    check_cpu_kernels()
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
