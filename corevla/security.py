"""Who may say what on the bus: zenoh TLS, user/password authentication and access control per role.

A deployment (``deploy/``) can run its router with

- **TLS** (``tls/HOST:PORT`` endpoints): the router presents ``zenoh.tls.cert``/``key``; every
  client checks it against ``zenoh.tls.root_ca`` (a client of another CA is refused at open);
  ``zenoh.tls.mtls`` makes the router ask the clients for certificates too;
- **user/password** (``zenoh.users_file`` on the router, zenoh's ``user:password`` lines; each
  client gives ``zenoh.user`` and the password from the environment variable named by
  ``zenoh.password_env``, never from a file of the project): a client without them is refused;
- **access control** (on by default once there are users): a user named ``<role>`` or
  ``<role>-<anything>`` may send and receive only what its role needs, by key expression
  (:data:`ROLE_RULES`); everything else is denied. A denied request gets no answer: the client
  sees "did not answer" at once, and the router's log names the denial.

What each role may do (``P`` = ``<zenoh.prefix>/*``, so one router serves every run of a prefix):

==============  =================================================================================
actor           publish its episodes and failures, ``submit`` to the queue, read the registry
worker          ``claim``, ``extend``, ``release``, ``reject`` and ``answer`` queue items, read the
                registry (oracle and human workers replay the episode's policy)
learner         read answered takeovers and ``consume`` them, read and publish registry versions,
                serve ``P/learner/**``
controller      read the queue, ask the learner, read the registry, move aliases (``champion``),
                record gate verdicts, hear episodes and heartbeats
queue           serve ``P/queue/**``
registry        serve ``P/registry/**`` and announce alias moves
admin           everything (a person: ``corevla registry alias``, ``gc``, ``queue`` commands)
router          everything (a linked site router; its own clients are checked by its own ACL)
==============  =================================================================================

Every role may hold its liveliness token, beat its heartbeat, ping the services and ask who is
alive (``corevla health``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from corevla.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

    from corevla.config import ZenohSection

MAX_USERS_FILE_BYTES = 1 << 20

REGISTRY_READ = ("ping", "resolve", "versions", "lineage", "search", "diff", "aliases", "alias_history", "alias_at",
                 "verify", "has_blob")
QUEUE_READ = ("ping", "stats", "ls", "show", "answered")
WORK = ("claim", "extend", "release", "reject", "answer")
CONTROL = (*REGISTRY_READ, "set_alias", "annotate_gate")  # the controller: gate verdicts, champion


def _rpc(service: str, ops: tuple[str, ...]) -> list[str]:
    return [f"{{P}}/{service}/rpc/{o}" for o in ops]


#: role → (what it may send: message kind → key expressions, what it may receive: kind → keys).
#: ``{P}`` stands for ``<zenoh.prefix>/*``.
ROLE_RULES: dict[str, dict[str, dict[str, list[str]]]] = {
    "actor": {
        "send": {"put": ["{P}/actors/*/episode", "{P}/actors/*/failure"],
                 "query": _rpc("queue", ("ping", "submit")) + _rpc("registry", REGISTRY_READ)
                 + ["{P}/registry/blob/*"],
                 "declare_subscriber": ["{P}/registry/events/**", "{P}/loop/phase"]},
        "receive": {"reply": _rpc("queue", ("ping", "submit")) + _rpc("registry", REGISTRY_READ)
                    + ["{P}/registry/blob/*"],
                    "put": ["{P}/registry/events/**", "{P}/loop/phase"]},
    },
    "worker": {
        "send": {"query": _rpc("queue", ("ping", *WORK)) + _rpc("registry", REGISTRY_READ) + ["{P}/registry/blob/*"]},
        "receive": {"reply": _rpc("queue", ("ping", *WORK)) + _rpc("registry", REGISTRY_READ)
                    + ["{P}/registry/blob/*"]},
    },
    "learner": {
        "send": {"query": _rpc("queue", (*QUEUE_READ, "consume")) + _rpc("registry", (*REGISTRY_READ, "publish"))
                 + ["{P}/registry/blob/*", "{P}/registry/upload/*"],
                 "declare_queryable": ["{P}/learner/**"], "reply": ["{P}/learner/**"]},
        "receive": {"reply": _rpc("queue", (*QUEUE_READ, "consume")) + _rpc("registry", (*REGISTRY_READ, "publish"))
                    + ["{P}/registry/blob/*", "{P}/registry/upload/*"],
                    "query": ["{P}/learner/**"]},
    },
    "controller": {
        "send": {"query": _rpc("queue", QUEUE_READ) + _rpc("registry", CONTROL) + ["{P}/registry/blob/*",
                                                                                  "{P}/learner/**"],
                 "declare_subscriber": ["{P}/actors/*/episode", "{P}/actors/*/failure", "{P}/heartbeat/**",
                                        "{P}/registry/events/**"],
                 "put": ["{P}/loop/phase"]},
        "receive": {"reply": _rpc("queue", QUEUE_READ) + _rpc("registry", CONTROL) + ["{P}/registry/blob/*",
                                                                                      "{P}/learner/**"],
                    "put": ["{P}/actors/*/episode", "{P}/actors/*/failure", "{P}/heartbeat/**",
                            "{P}/registry/events/**"]},
    },
    "queue": {
        "send": {"declare_queryable": ["{P}/queue/**"], "reply": ["{P}/queue/**"]},
        "receive": {"query": ["{P}/queue/**"]},
    },
    "registry": {
        "send": {"declare_queryable": ["{P}/registry/**"], "reply": ["{P}/registry/**"],
                 "put": ["{P}/registry/events/**"]},
        "receive": {"query": ["{P}/registry/**"]},
    },
    "admin": {"send": {"*": ["**"]}, "receive": {"*": ["**"]}},
    "router": {"send": {"*": ["**"]}, "receive": {"*": ["**"]}},
}

#: what every role may do: its liveliness token and heartbeat, ping, ``corevla health``.
COMMON_RULES: dict[str, dict[str, list[str]]] = {
    "send": {"liveliness_token": ["{P}/alive/**"], "put": ["{P}/heartbeat/**"],
             "liveliness_query": ["{P}/alive/**"], "declare_liveliness_subscriber": ["{P}/alive/**"],
             "query": ["{P}/queue/rpc/ping", "{P}/registry/rpc/ping", "{P}/learner/rpc/ping"]},
    "receive": {"liveliness_token": ["{P}/alive/**"], "reply": ["{P}/alive/**", "{P}/queue/rpc/ping",
                                                                  "{P}/registry/rpc/ping", "{P}/learner/rpc/ping"]},
}

def _with_replicas(keys: list[str]) -> list[str]:
    """``keys`` and the same keys under every replica of their service (``{P}/<service>/at/*/…``,
    where clients address one replica: :class:`corevla.rpc.RpcClient`)."""
    out = []
    for k in keys:
        out.append(k)
        head, sep, rest = k.partition("/")  # "{P}", "<service>/…"
        service, sep2, tail = rest.partition("/")
        if service in ("queue", "registry", "learner") and tail and not tail.startswith("**"):
            out.append(f"{head}/{service}/at/*/{tail}")
    return out


for _rules in (*ROLE_RULES.values(), COMMON_RULES):
    for _side in _rules.values():
        for _kind in ("query", "reply"):
            if _kind in _side:
                _side[_kind] = _with_replicas(_side[_kind])

MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
            "declare_liveliness_subscriber", "liveliness_query")


def role_of(user: str) -> str:
    """The role of a user name: ``actor`` for ``actor`` or ``actor-site2``."""
    role = user.split("-", 1)[0]
    if role not in ROLE_RULES:
        raise ConfigError([f"user {user!r}: its role {role!r} is not one of {', '.join(ROLE_RULES)} "
                           "(name users <role> or <role>-<anything>)"])
    return role


def read_users(path: str | Path) -> list[str]:
    """The user names of a zenoh ``user:password`` file, every problem at once."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError([f"zenoh.users_file {str(p)!r} is not a file (expected lines user:password)"])
    if p.stat().st_size > MAX_USERS_FILE_BYTES:
        raise ConfigError([f"zenoh.users_file {str(p)!r} is over {MAX_USERS_FILE_BYTES} bytes"])
    users, problems = [], []
    for n, line in enumerate(p.read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            problems.append(f"{p}:{n}: expected user:password, got a line of {len(line)} characters")
            continue
        try:
            role_of(user)
        except ConfigError as exc:
            problems.extend(f"{p}:{n}: {e}" for e in exc.problems)
            continue
        users.append(user)
    if problems:
        raise ConfigError(problems)
    if not users:
        raise ConfigError([f"zenoh.users_file {str(p)!r} has no users"])
    return users


def access_control(prefix: str, users: list[str]) -> dict[str, Any]:
    """zenoh's ``access_control`` section: deny by default, each user's role rules allowed."""
    root = f"{prefix}/*"
    rules, policies, subjects = [], [], []
    by_role: dict[str, list[str]] = {}
    for user in users:
        by_role.setdefault(role_of(user), []).append(user)
    for role, names in sorted(by_role.items()):
        subjects.append({"id": role, "usernames": sorted(names)})
        ids = []
        for side, flow in (("send", "ingress"), ("receive", "egress")):
            merged: dict[str, set[str]] = {}
            for table in (ROLE_RULES[role][side], COMMON_RULES[side]):
                for kind, keys in table.items():
                    for k in (MESSAGES if kind == "*" else (kind,)):
                        merged.setdefault(k, set()).update(key.replace("{P}", root) for key in keys)
            for kind, keys in sorted(merged.items()):
                rid = f"{role}-{side}-{kind}"
                rules.append({"id": rid, "messages": [kind], "flows": [flow], "permission": "allow",
                              "key_exprs": sorted(keys)})
                ids.append(rid)
        policies.append({"id": f"{role}-policy", "rules": ids, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def apply(cfg: "zenoh.Config", zc: "ZenohSection", mode: str) -> None:
    """Insert the TLS, authentication and (routers) access control settings of ``zc`` into ``cfg``."""
    tls = zc.tls
    if tls.root_ca:
        cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls.root_ca)))
    if tls.cert or tls.key:
        if not (tls.cert and tls.key):
            raise ConfigError(["zenoh.tls.cert and zenoh.tls.key go together (the certificate and its private key)"])
        if mode == "router":
            cfg.insert_json5("transport/link/tls/listen_certificate", json.dumps(str(tls.cert)))
            cfg.insert_json5("transport/link/tls/listen_private_key", json.dumps(str(tls.key)))
        cfg.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(tls.cert)))
        cfg.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(tls.key)))
    if tls.mtls:
        cfg.insert_json5("transport/link/tls/enable_mtls", "true")
    if not tls.verify_name:
        cfg.insert_json5("transport/link/tls/verify_name_on_connect", "false")
    for f in (tls.root_ca, tls.cert, tls.key):
        if f and not Path(f).is_file():
            raise ConfigError([f"zenoh.tls: {str(f)!r} is not a file"])
    if zc.user:
        password = os.environ.get(zc.password_env, "")
        if not password:
            raise ConfigError([f"zenoh.user is {zc.user!r} but the environment variable {zc.password_env} "
                               "(zenoh.password_env) holding its password is empty or unset"])
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(zc.user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if zc.users_file and mode == "router":
        users = read_users(zc.users_file)
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(zc.users_file)))
        if zc.acl:
            cfg.insert_json5("access_control", json.dumps(access_control(zc.prefix, users)))
