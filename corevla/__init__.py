"""corevla: shared contracts of every role (config, wire schemas, scenarios, policy, replay, transport)."""

from corevla.numerics import pin_cpu_kernels as _pin_cpu_kernels

_pin_cpu_kernels()  # before torch runs anything: every x86-64 machine fits the same weights
