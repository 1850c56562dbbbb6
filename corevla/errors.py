"""The exception types of corevla: each names the bad value and what was expected."""

from __future__ import annotations

import difflib


class CorevlaError(Exception):
    """Base class of the errors corevla reports to a user (the CLI prints them without a traceback)."""

    exit_code = 1


class ConfigError(CorevlaError):
    """One or more configuration problems, all reported at once."""

    exit_code = 2

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"invalid configuration ({len(self.problems)} problem(s)):\n{lines}")


class UnknownScenarioError(CorevlaError, KeyError):
    """A scenario family name that the suite does not know."""

    exit_code = 2

    def __init__(self, name: str, known: list[str]) -> None:
        self.name, self.known = name, list(known)
        close = difflib.get_close_matches(name, self.known, n=3)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        super().__init__(f"unknown scenario family {name!r}; known families: {', '.join(self.known)}.{hint}")

    def __str__(self) -> str:  # KeyError would quote the message
        return self.args[0]


class ReplayError(CorevlaError):
    """A replay key or episode file that cannot be replayed."""

    exit_code = 3
