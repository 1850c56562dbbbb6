"""Zenoh wiring shared by every role: session configs, key expressions, helpers.

Every role talks to the others only over zenoh, under one key prefix per run
(``<prefix>/<run>``). The embedded run opens a router-mode session on loopback with
multicast scouting off and points every role at it; a multi-machine run points the same
roles at a router of ``deploy/``.

Every key expression is built here, by :class:`Keys` (``P`` = ``<zenoh.prefix>/<run.name>``):

==========================================  =============================================
``P/actors/<id>/episode``                    :class:`~corevla.schemas.EpisodeSummary` JSON
``P/actors/<id>/failure``                    :class:`~corevla.schemas.FailureReport` JSON (only
                                             when the actor does not submit to the queue)
``P/heartbeat/<role>/<id>``                  ``{"role", "id", "seq", "time", "progress"}``
``P/alive/<role>/<id>``                      liveliness token, held while the role runs
``P/queue/rpc/<op>``                         takeover-queue requests (see :mod:`takeover.service`)
``P/registry/rpc/<op>``                      registry requests (see :mod:`registry.service`)
``P/registry/blob/<sha256>``                 registry blob download, in chunks
``P/registry/upload/<sha256>``               registry blob upload, in chunks
``P/registry/events/<model>/<alias>``        :class:`~corevla.registry_api.AliasMove` on every alias move
``P/learner/rpc/<op>``                       learner worker requests (see :mod:`learner.worker`)
==========================================  =============================================
"""

from __future__ import annotations

import json
import socket
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from corevla.errors import ConfigError

if TYPE_CHECKING:
    from corevla.config import ZenohSection


@dataclass(frozen=True)
class ServiceKeys:
    """The key expressions of one request/reply service under ``base`` (``P/<service>``)."""

    base: str

    def rpc(self, op: str = "*") -> str:
        return f"{self.base}/rpc/{op}"

    def endpoint(self, kind: str, name: str = "*") -> str:
        """A raw endpoint of the service, e.g. ``P/registry/blob/<sha256>``."""
        return f"{self.base}/{kind}/{name}"

    def replica(self, ident: str) -> ServiceKeys:
        """The keys of one replica of the service (``P/<service>/at/<id>/…``): a client that
        addresses one replica reaches it alone, however the routers between them are linked."""
        return ServiceKeys(f"{self.base}/at/{ident}")

    @property
    def role(self) -> str:
        """The role name of the service (its liveliness tokens are ``P/alive/<role>/<id>``)."""
        return self.base.rsplit("/", 1)[-1]

    def alive(self, ident: str = "*") -> str:
        return f"{self.base.rsplit('/', 1)[0]}/alive/{self.role}/{ident}"

    def parse(self, key: str) -> tuple[str, str]:
        """(kind, last chunk) of a key expression under this service (or one of its replicas)."""
        kind, last = str(key).rsplit("/", 2)[-2:]
        return kind, last


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    prefix: str
    run: str

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.run}"

    def episode(self, actor: str = "*") -> str:
        return f"{self.root}/actors/{actor}/episode"

    def failure(self, actor: str = "*") -> str:
        return f"{self.root}/actors/{actor}/failure"

    def heartbeat(self, role: str = "*", ident: str = "*") -> str:
        return f"{self.root}/heartbeat/{role}/{ident}"

    def alive(self, role: str = "*", ident: str = "*") -> str:
        return f"{self.root}/alive/{role}/{ident}"

    @property
    def queue(self) -> ServiceKeys:
        return ServiceKeys(f"{self.root}/queue")

    @property
    def registry(self) -> ServiceKeys:
        return ServiceKeys(f"{self.root}/registry")

    @property
    def learner(self) -> ServiceKeys:
        return ServiceKeys(f"{self.root}/learner")

    def loop_phase(self) -> str:
        """Where the loop's controller says its phase (``collect``, ``gate``, …), about once a second."""
        return f"{self.root}/loop/phase"

    def registry_event(self, model: str = "*", alias: str = "*") -> str:
        return f"{self.root}/registry/events/{model}/{alias}"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` (IPv4 or IPv6) that was free a moment ago.

    zenoh does not report the port it bound for ``:0``, so the launcher picks one first.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def concrete_endpoints(endpoints: list[str]) -> list[str]:
    """Replace a port of 0 in ``tcp/HOST:0`` endpoints with a free port."""
    out = []
    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.rpartition(":")
        if not proto or not host or not port.isdigit():
            raise ConfigError([f"zenoh endpoint {ep!r} is not of the form PROTO/HOST:PORT (e.g. tcp/127.0.0.1:7447)"])
        out.append(f"{proto}/{host}:{free_port(host.strip('[]'))}" if port == "0" else ep)
    return out


def session_config(mode: str, listen: list[str] = (), connect: list[str] = (), scouting: bool = False,
                   security: "ZenohSection | None" = None) -> zenoh.Config:
    """A zenoh config: ``mode`` peer / client / router, explicit endpoints, scouting off by default;
    ``security`` (the ``zenoh`` config section) adds its TLS, user/password and access control
    (:func:`corevla.security.apply`)."""
    if mode not in ("peer", "client", "router"):
        raise ConfigError([f"zenoh mode {mode!r}; expected peer, client or router"])
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(scouting)))
    cfg.insert_json5("scouting/gossip/enabled", json.dumps(bool(scouting)))
    if security is not None:
        from corevla import security as sec

        sec.apply(cfg, security, mode)
    return cfg


def open_session(mode: str, listen: list[str] = (), connect: list[str] = (), scouting: bool = False,
                 security: "ZenohSection | None" = None, *, config: zenoh.Config | None = None) -> zenoh.Session:
    """Open a session; a connect endpoint that does not answer (or refuses our credentials or
    certificate) is a clear error."""
    try:
        return zenoh.open(config or session_config(mode, listen, connect, scouting, security))
    except zenoh.ZError as exc:
        hint = ""
        if connect and security is not None and (security.user or security.tls.root_ca):
            hint = (" (or it refused this session's credentials or certificate: check zenoh.user, "
                    f"${security.password_env} and zenoh.tls.root_ca)")
        elif connect:
            hint = " (is a router listening there? one with authentication refuses a client without zenoh.user)"
        raise ConfigError([f"cannot open a zenoh session (mode {mode}, listen {list(listen)}, "
                           f"connect {list(connect)}): {exc}{hint}"]) from exc


def open_client(connect: list[str], timeout: float = 60.0, scouting: bool = False,
                security: "ZenohSection | None" = None) -> zenoh.Session:
    """A client session, retrying while the router at ``connect`` is still starting (up to ``timeout`` s).

    A bad security setting (a missing certificate file, an unset password) fails at once;
    refused credentials look like a router not yet up to zenoh, so they fail after ``timeout``.
    """
    from corevla.retry import retry

    zcfg = session_config("client", connect=connect, scouting=scouting, security=security)
    return retry(lambda: open_session("client", connect=connect, scouting=scouting, security=security,
                                      config=zcfg),
                 on=(ConfigError,), max_wait_s=timeout, base_s=0.1, cap_s=1.0,
                 what=f"connecting to {', '.join(connect)}")


def put_reliable(session: zenoh.Session, key: str, payload: bytes) -> None:
    """Publish with back-pressure (BLOCK) instead of dropping under load."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


class Heartbeat:
    """Progress heartbeats plus a liveliness token for one role instance."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, ident: str) -> None:
        self.session, self.key = session, keys.heartbeat(role, ident)
        self.role, self.ident, self.seq = role, ident, 0
        self.token = session.liveliness().declare_token(keys.alive(role, ident))

    def beat(self, **progress) -> None:
        self.seq += 1
        msg = {"role": self.role, "id": self.ident, "seq": self.seq, "time": time.time(), "progress": progress}
        put_reliable(self.session, self.key, json.dumps(msg).encode())

    def close(self) -> None:
        self.token.undeclare()


#: the loop's phases in which the embedded run's actors wait (the controller drives episodes then)
HOLD_PHASES = frozenset({"gate", "census"})


class PhaseListener:
    """An actor's ear on the loop's phase (:meth:`Keys.loop_phase`): called, it says whether to
    wait before the next episode: the last phase heard is one of :data:`HOLD_PHASES` and was heard
    within ``stale_s`` (a controller that stopped speaking holds nobody)."""

    def __init__(self, session: zenoh.Session, keys: Keys, stale_s: float = 5.0) -> None:
        self.phase, self.at, self.stale_s = "", 0.0, stale_s
        self._sub = session.declare_subscriber(keys.loop_phase(), self._heard)

    def _heard(self, sample) -> None:
        try:
            self.phase, self.at = sample.payload.to_bytes().decode()[:32], time.monotonic()
        except (UnicodeDecodeError, AttributeError):
            pass

    def __call__(self) -> bool:
        return self.phase in HOLD_PHASES and time.monotonic() - self.at < self.stale_s

    def close(self) -> None:
        self._sub.undeclare()
