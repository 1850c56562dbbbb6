"""The numerics every machine shares (corevla.numerics): the CPU kernels torch runs and the threads a fit uses."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

from corevla import numerics
from corevla.numerics import CAPABILITY_ENV, MKL_ENV, fit_threads
from corevla.policy.network import PolicySpec, build_policy
from learner.train import fit_bc

X86 = numerics.x86_64()

PROBE = ("import json, os, torch; import corevla; from corevla.numerics import check_cpu_kernels; "
         "x = torch.randn(64, 64); (x @ x).sum(); "
         "print(json.dumps({'cap': check_cpu_kernels(), 'aten': os.environ.get('ATEN_CPU_CAPABILITY'), "
         "'mkl': os.environ.get('MKL_ENABLE_INSTRUCTIONS')}))")


def _probe(env_extra: dict[str, str], first: str = "") -> tuple[dict, str]:
    env = {k: v for k, v in os.environ.items() if k not in (CAPABILITY_ENV, MKL_ENV)}
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", first + PROBE], env=env, capture_output=True, text=True, timeout=120,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1]), out.stderr


@pytest.mark.skipif(not X86, reason="the AVX2 pin is for x86-64 CPUs; other architectures keep their kernels")
def test_importing_corevla_pins_torch_to_the_avx2_kernels_on_x86_64():
    got, err = _probe({})
    assert got == {"cap": "AVX2", "aten": "avx2", "mkl": "AVX2"}, (got, err)
    assert "not AVX2" not in err


@pytest.mark.skipif(not X86, reason="the AVX2 pin is for x86-64 CPUs; other architectures keep their kernels")
def test_an_explicit_capability_is_kept_and_warned_about():
    got, err = _probe({CAPABILITY_ENV: "default"})
    assert got["cap"] == "DEFAULT" and got["aten"] == "default"
    assert "torch runs DEFAULT CPU kernels, not AVX2 (ATEN_CPU_CAPABILITY=default)" in err


@pytest.mark.skipif(not X86, reason="the AVX2 pin is for x86-64 CPUs; other architectures keep their kernels")
def test_torch_run_before_corevla_is_imported_is_warned_about_when_the_cpu_has_more_than_avx2():
    first = "import torch; torch.ones(3).sum(); "
    got, err = _probe({}, first)
    native = subprocess.run([sys.executable, "-c", "import torch; print(torch.backends.cpu.get_cpu_capability())"],
                            env={k: v for k, v in os.environ.items() if k not in (CAPABILITY_ENV, MKL_ENV)},
                            capture_output=True, text=True, check=True).stdout.strip()
    assert got["cap"] == native
    if native == "AVX2":  # a CPU without AVX-512 runs AVX2 kernels either way: nothing to warn about
        assert "not AVX2" not in err
    else:
        assert f"torch runs {native} CPU kernels, not AVX2 (torch ran a kernel before corevla was imported)" in err


def test_not_on_x86_64_the_environment_is_left_alone(monkeypatch):
    monkeypatch.setattr(numerics.platform, "machine", lambda: "aarch64")
    monkeypatch.delenv(CAPABILITY_ENV, raising=False)
    monkeypatch.delenv(MKL_ENV, raising=False)
    numerics.pin_cpu_kernels()
    assert CAPABILITY_ENV not in os.environ and MKL_ENV not in os.environ


def _bc_weights(outer_threads: int) -> dict[str, torch.Tensor]:
    spec = PolicySpec()
    g = torch.Generator().manual_seed(3)
    obs = torch.randn((512, *spec.obs_shape), generator=g)
    data = TensorDict({"observation": obs, "action": torch.randint(0, spec.num_actions, (512,), generator=g)},
                      batch_size=[512])
    net = build_policy(spec, seed=0)
    before = torch.get_num_threads()
    torch.set_num_threads(outer_threads)
    try:
        with fit_threads(2):
            assert torch.get_num_threads() == 2
            fit_bc(net, data, epochs=2, lr=1e-3, batch_size=128, seed=0)
        assert torch.get_num_threads() == outer_threads  # restored
    finally:
        torch.set_num_threads(before)
    assert numerics.record(2) == {"cpu_kernels": torch.backends.cpu.get_cpu_capability(), "threads": 2}
    return {k: v.clone() for k, v in net.state_dict().items()}


def test_a_fit_gives_the_same_weights_whatever_the_process_thread_count():
    one, three = _bc_weights(1), _bc_weights(3)
    assert one.keys() == three.keys()
    for k in one:
        assert torch.equal(one[k], three[k]), k
