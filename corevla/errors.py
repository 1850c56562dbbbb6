"""The errors corevla reports, and the one table of exit codes they map to.

Every error a user can meet is a :class:`CorevlaError`: its message names the bad value and
what was expected, and its class fixes the process exit code (:class:`ExitCode`: no two
kinds of error share a code, so a CI runner can act on it) and the ``kind`` it travels under
over the wire. A service answers a failed request with :meth:`CorevlaError.to_wire`; the
client raises :func:`error_from_wire`, the same class with the same fields, and the process
exits with the same code as if the error had happened locally.

The small set, by exit code:

====  ==================  ==========================================================
code  class               meaning
====  ==================  ==========================================================
0                         success
1     CorevlaError        the command ran and failed (a replay mismatch; a registry
                          or queue operation that cannot be carried out)
2     BadInputError       bad arguments, configuration or message
                          (:class:`ConfigError`, :class:`WireError`), an unknown name
                          (:class:`NotFoundError`), nothing to learn from
3     ReplayError         an episode that cannot be replayed
4     AliasConflictError  an alias compare-and-set that lost (``corevla.registry_api``)
5     IntegrityError      corrupt, foreign or missing bytes: a blob, a checkpoint, a
                          dataset, a database
6     ProtectedAliasError a protected alias moved without promotion or ``--force``
7     TrainingDiverged    a training loss became NaN or infinite (``learner.train``)
8     LeaseError          a lease that is unknown, expired or someone else's
                          (``corevla.takeover``)
9     AnswerRejected      a takeover answer that does not hold on re-simulation
10    ServiceUnavailable  a service that did not answer (or answered nonsense)
11    StoreOwnedError     a store whose single owner is another process
12    (a verdict)         ``corevla gate``: inconclusive at its budget (never promoted);
                          a rejected candidate exits 1, a promoted one 0
====  ==================  ==========================================================
"""

from __future__ import annotations

import difflib
import enum
from typing import Any, ClassVar


class ExitCode(enum.IntEnum):
    """Process exit codes; every error class has its own (see the module table)."""

    OK = 0
    FAILED = 1
    BAD_INPUT = 2
    REPLAY = 3
    ALIAS_CONFLICT = 4
    INTEGRITY = 5
    PROTECTED_ALIAS = 6
    TRAINING_DIVERGED = 7
    LEASE = 8
    ANSWER_REJECTED = 9
    UNAVAILABLE = 10
    STORE_OWNED = 11
    GATE_INCONCLUSIVE = 12  # a verdict, not an error: the gate could not decide within its budget


_KINDS: dict[str, type[CorevlaError]] = {}


class CorevlaError(Exception):
    """Base class of the errors corevla reports to a user (the CLI prints them without a traceback).

    Subclasses set ``exit_code`` and ``kind`` (the name it travels under over the wire); a
    subclass with fields of its own overrides :meth:`wire_extra` and :meth:`from_wire`.
    """

    exit_code: ClassVar[ExitCode] = ExitCode.FAILED
    kind: ClassVar[str] = "error"

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        if "kind" in cls.__dict__:
            _KINDS[cls.kind] = cls

    def wire_extra(self) -> dict[str, Any]:
        """Fields beyond the message that a client needs to rebuild this error."""
        return {}

    def to_wire(self) -> dict[str, Any]:
        return {"type": self.kind, "message": str(self), "exit_code": int(self.exit_code), **self.wire_extra()}

    @classmethod
    def from_wire(cls, message: str, doc: dict[str, Any]) -> CorevlaError:
        return cls(message)

    def __str__(self) -> str:  # subclasses that are also KeyErrors would quote the message
        return str(self.args[0]) if self.args else ""


_KINDS[CorevlaError.kind] = CorevlaError


class BadInputError(CorevlaError):
    """Bad arguments or input: the message says what was given and what is expected."""

    exit_code = ExitCode.BAD_INPUT
    kind = "bad_input"


class ConfigError(BadInputError):
    """One or more configuration problems, all reported at once."""

    kind = "config"

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid configuration ({len(self.problems)} problem(s)):\n{lines}")

    def wire_extra(self) -> dict[str, Any]:
        return {"problems": self.problems}

    @classmethod
    def from_wire(cls, message: str, doc: dict[str, Any]) -> ConfigError:
        return cls([str(p) for p in doc.get("problems") or [message]])


class WireError(BadInputError):
    """A message or request that is malformed, of the wrong schema, or too large."""

    kind = "bad_request"


class NotFoundError(BadInputError, KeyError):
    """A name that resolves to nothing (a scenario family, a registry reference, a queue item);
    the message names the closest known names.

    Args:
        what: what kind of name, e.g. ``"scenario family"``.
        name: the name that was asked for.
        known: the names that exist (for the hint; the closest are named).
        why: an optional reason, shown in brackets.
        hint: an explicit hint instead of the closest names.
        message: the whole message instead of ``unknown <what> <name>…``.
    """

    kind = "not_found"

    def __init__(self, what: str, name: str, known: list[str] | tuple[str, ...] = (), *, why: str = "",
                 hint: str | None = None, message: str | None = None) -> None:
        self.what, self.name, self.known = what, name, list(known)
        if hint is None:
            close = difflib.get_close_matches(name, self.known, n=5, cutoff=0.4)
            starts = [k for k in self.known if name and k.startswith(name)][:5]
            if starts or close:
                hint = f"; did you mean {', '.join(starts or close)}?"
            elif self.known:
                more = ", …" if len(self.known) > 10 else ""
                hint = f"; known: {', '.join(self.known[:10])}{more}"
            else:
                hint = ""
        super().__init__(message or f"unknown {what} {name!r}{f' ({why})' if why else ''}{hint}")

    def wire_extra(self) -> dict[str, Any]:
        return {"what": self.what, "name": self.name, "known": self.known[:50]}

    @classmethod
    def from_wire(cls, message: str, doc: dict[str, Any]) -> NotFoundError:
        exc = cls(str(doc.get("what", "name")), str(doc.get("name", "")), list(doc.get("known") or []), hint="")
        exc.args = (message,)
        return exc


class ReplayError(CorevlaError):
    """A replay key or episode file that cannot be replayed."""

    exit_code = ExitCode.REPLAY
    kind = "replay"


class IntegrityError(CorevlaError):
    """Bytes that do not hash to what was recorded, or that are missing, truncated or foreign
    (a blob, a checkpoint, a dataset, a database file)."""

    exit_code = ExitCode.INTEGRITY
    kind = "integrity"

    def __init__(self, message: str, where: str = "", expected: str = "", found: str = "") -> None:
        self.where, self.expected, self.found = where, expected, found
        super().__init__(message)

    def wire_extra(self) -> dict[str, Any]:
        return {"where": self.where, "expected": self.expected, "found": self.found}

    @classmethod
    def from_wire(cls, message: str, doc: dict[str, Any]) -> IntegrityError:
        return cls(message, str(doc.get("where", "")), str(doc.get("expected", "")), str(doc.get("found", "")))


class ServiceUnavailable(CorevlaError):
    """A service that did not answer, or answered with something that is not a reply."""

    exit_code = ExitCode.UNAVAILABLE
    kind = "unavailable"


class StoreOwnedError(CorevlaError):
    """A durable store (the takeover queue's database) that another process owns right now."""

    exit_code = ExitCode.STORE_OWNED
    kind = "store_owned"


def error_from_wire(doc: Any) -> CorevlaError:
    """The exception a service reported in an error reply (an unknown kind: :class:`CorevlaError`)."""
    if not isinstance(doc, dict):
        return CorevlaError(str(doc))
    cls = _KINDS.get(str(doc.get("type")), CorevlaError)
    message = str(doc.get("message", "service error"))
    try:
        return cls.from_wire(message, doc)
    except (TypeError, ValueError):  # its fields are not what the kind carries: keep the message
        return CorevlaError(f"{message} (a malformed {str(doc.get('type'))[:40]!r} error reply)")


def error_kinds() -> dict[str, type[CorevlaError]]:
    """Every error class by its wire kind (for the documentation and the tests)."""
    return dict(_KINDS)
