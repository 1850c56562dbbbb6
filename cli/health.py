"""``corevla health``: is a role up? (its liveliness token, as a readiness probe uses it)."""

from __future__ import annotations

import time
from typing import Annotated, Optional

import typer

from cli.common import ConfigOpt, ConnectOpt, JsonOpt, SetOpt, WorkdirOpt, emit_json, handle_errors, load_cfg, out
from corevla.errors import BadInputError, ConfigError, ServiceUnavailable

ROLES = ("queue", "registry", "learner", "takeover", "actor", "controller")


@handle_errors
def health(role: Annotated[str, typer.Option(help=f"The role: {', '.join(ROLES)}.")],
           ident: Annotated[Optional[str], typer.Option("--id", help="One instance (default: any).")] = None,
           timeout_s: Annotated[float, typer.Option("--timeout", help="[s] how long to wait for the answer.")] = 5.0,
           connect: ConnectOpt = None, config: ConfigOpt = None, set_: SetOpt = None, workdir: WorkdirOpt = None,
           as_json: JsonOpt = False) -> None:
    """Exit 0 when the role holds its liveliness token on the router (it is running and
    connected), 10 when none answers: what the Kubernetes manifests and the compose file of
    ``deploy/`` use as readiness and health checks."""
    from orchestrator.wiring import client_session, keys_of

    if role not in ROLES:
        raise BadInputError(f"--role {role!r}: expected one of {', '.join(ROLES)}")
    cfg = load_cfg(config, set_, workdir)
    try:
        session = client_session(cfg, connect, wait_s=timeout_s)
    except ConfigError as exc:  # nothing answers at the endpoint: the role is not reachable
        raise ServiceUnavailable(f"no router answers for the {role} role: {exc}") from None
    try:
        key = keys_of(cfg).alive(role, ident or "*")
        deadline, alive = time.monotonic() + timeout_s, []
        while not alive and time.monotonic() < deadline:
            alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                           session.liveliness().get(key, timeout=max(0.1, deadline - time.monotonic())) if r.ok)
            if not alive:
                time.sleep(0.2)
    finally:
        session.close()
    if as_json:
        emit_json({"role": role, "alive": alive})
    elif alive:
        out.print(f"{role}: {', '.join(alive)} alive", highlight=False)
    if not alive:
        raise ServiceUnavailable(f"no {role} role{' ' + ident if ident else ''} holds its liveliness token at {key} "
                                 f"(waited {timeout_s:g} s)")
