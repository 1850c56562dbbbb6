"""The takeover queue's durable state: one SQLite file (WAL, ``synchronous=FULL``; the embedded
default, one owning process) or a PostgreSQL schema (several service replicas over one database;
see :mod:`corevla.sql`).

Every state change is committed before it is acknowledged. Items are keyed by the report's
episode id, so a resubmission is idempotent. Claims are leases with a visibility timeout:
:meth:`QueueStore.sweep` returns expired ones to pending, and after ``max_attempts``
claims an item goes to the dead letters with the reasons.

Priority (fixed at submit): ``severity + 0.25 · rarity + 0.25 · novelty`` where rarity is
``1 / (1 + items of the family submitted before)`` and novelty ``1 / (1 + items in the same
cluster)`` (counts kept in memory, loaded from the database at start). The cluster groups near-identical failures: same family and reason, ego speed in
5 m/s bins, gap to the object ahead in 10 m bins, and the kind of that object. Human claims
skip clusters a human has already claimed or answered, so a human budget is not spent on
duplicates; per-round budgets cap the answers of each worker kind.

On PostgreSQL the same transactions run in every replica at once, so what SQLite's single
writer serialises is serialised by advisory locks held to commit: submits (the priority's
counts), the claims of a kind with a budget and human claims (budget and cluster checks); a
claim takes its row ``FOR UPDATE SKIP LOCKED``, a lease operation locks its row, and the sweeper
of one replica at a time works (the others skip the round).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from pathlib import Path
from typing import Callable, Collection

import pydantic

from corevla.bank import BankAck, BankCase, BankOutcome, BankSource, BankStats, seed_set_of
from corevla.durable import OwnerLock
from corevla.errors import BadInputError, IntegrityError, NotFoundError
from corevla.schemas import FailureReport
from corevla.sql import Database, Migration, Schema, SqliteDatabase
from corevla.takeover import (
    AnsweredTakeover,
    AnswerRejected,
    Claim,
    ConsumeResult,
    ItemState,
    LeaseError,
    QueueItem,
    QueueStats,
    SubmitAck,
    TakeoverOutcome,
    TakeoverPage,
    TakeoverRecord,
    WorkerKind,
)

log = logging.getLogger(__name__)

FORMAT = "corevla.queue/1"

# the end of the items table and its indexes, alike in both dialects
_ITEMS_TAIL = """\
    answered_kind TEXT, answered_round INTEGER, consumed_round INTEGER,
    dead_reason TEXT,
    report TEXT NOT NULL,
    record TEXT
);
CREATE INDEX items_pending ON items (state, priority DESC, submitted_at);
CREATE INDEX items_cluster ON items (cluster);
"""

_SCHEMA = """
CREATE TABLE items (
    id TEXT PRIMARY KEY,
    state TEXT NOT NULL,
    family TEXT NOT NULL,
    reason TEXT NOT NULL,
    severity REAL NOT NULL,
    priority REAL NOT NULL,
    cluster TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    submitted_at REAL NOT NULL,
    updated_at REAL NOT NULL,
    lease_id TEXT, lease_worker TEXT, lease_kind TEXT, lease_expires REAL,
""" + _ITEMS_TAIL + """CREATE TABLE events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT, item_id TEXT NOT NULL, state TEXT NOT NULL, at REAL NOT NULL,
    worker TEXT, detail TEXT NOT NULL DEFAULT ''
);
CREATE INDEX events_item ON events (item_id, seq);
CREATE INDEX events_at ON events (state, at);
"""

_PG_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
INSERT INTO meta VALUES ('format', 'corevla.queue/1'), ('round', '1'),
                        ('created_at', EXTRACT(EPOCH FROM clock_timestamp())::TEXT);
CREATE TABLE items (
    id TEXT PRIMARY KEY,
    state TEXT NOT NULL CHECK (state IN ('pending', 'claimed', 'answered', 'consumed', 'dead')),
    family TEXT NOT NULL,
    reason TEXT NOT NULL,
    severity DOUBLE PRECISION NOT NULL,
    priority DOUBLE PRECISION NOT NULL,
    cluster TEXT NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    submitted_at DOUBLE PRECISION NOT NULL,
    updated_at DOUBLE PRECISION NOT NULL,
    lease_id TEXT UNIQUE, lease_worker TEXT, lease_kind TEXT, lease_expires DOUBLE PRECISION,
""" + _ITEMS_TAIL + """CREATE TABLE counts (kind TEXT NOT NULL, key TEXT NOT NULL, n BIGINT NOT NULL, PRIMARY KEY (kind, key));
CREATE TABLE events (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY, item_id TEXT NOT NULL, state TEXT NOT NULL,
    at DOUBLE PRECISION NOT NULL, worker TEXT, detail TEXT NOT NULL DEFAULT ''
);
CREATE INDEX events_item ON events (item_id, seq);
CREATE INDEX events_at ON events (state, at);
"""

# the regression bank (corevla.bank): cases and the outcomes of versions on them
_BANK = """
CREATE TABLE IF NOT EXISTS bank_cases (
    family TEXT NOT NULL, seed BIGINT NOT NULL, seed_set TEXT NOT NULL, source TEXT NOT NULL,
    first_seen {real} NOT NULL, reason TEXT, episode_id TEXT,
    PRIMARY KEY (family, seed)
);
CREATE TABLE IF NOT EXISTS bank_outcomes (
    family TEXT NOT NULL, seed BIGINT NOT NULL, version TEXT NOT NULL, success INTEGER NOT NULL,
    driving_score {real}, reason TEXT, source TEXT NOT NULL, at {real} NOT NULL,
    PRIMARY KEY (family, seed, version)
);
CREATE INDEX IF NOT EXISTS bank_outcomes_case ON bank_outcomes (family, seed);
CREATE TABLE IF NOT EXISTS bank_episodes (
    episode_id TEXT PRIMARY KEY, family TEXT NOT NULL, seed BIGINT NOT NULL
);
CREATE INDEX IF NOT EXISTS bank_episodes_case ON bank_episodes (family, seed);
"""
_BANK_SQLITE = _BANK.format(real="REAL")

SCHEMA = Schema(store="queue", fmt=FORMAT, sqlite=_SCHEMA + _BANK_SQLITE, meta={"round": "1"},
                postgres=(Migration(1, "items, events, meta", _PG_V1),
                          Migration(2, "regression bank", _BANK.format(real="DOUBLE PRECISION"))))


def _succeeded(report: FailureReport) -> bool:
    """Whether the flagged episode still succeeded (a near miss on a completed route)."""
    done = report.metrics.get("route_completion")
    return not report.reason.terminal and isinstance(done, (int, float)) and done >= 1.0


def _score(x) -> float | None:
    """A driving score in [0, 1] from a report's metrics, or None."""
    return min(max(float(x), 0.0), 1.0) if isinstance(x, (int, float)) else None


def cluster_of(report: FailureReport) -> str:
    """The cluster of near-identical failures a report belongs to."""
    s = report.situation or {}
    speed = s.get("ego_speed")
    gap = s.get("gap")
    parts = [report.replay_key.family, report.reason.value,
             f"v{int(speed // 5)}" if isinstance(speed, (int, float)) else "v?",
             f"g{min(int(gap // 10), 6)}" if isinstance(gap, (int, float)) else "g-",
             str(s.get("other_kind", "-"))]
    return "/".join(parts)


Verifier = Callable[[TakeoverRecord, FailureReport], None]  # raises AnswerRejected when the answer does not hold


class QueueStore:
    """The queue's single owner of its database. Implements :class:`corevla.takeover.TakeoverQueue`.

    Opening a SQLite file takes ``<path>.lock``: while one process holds the store, a second
    one (a second service, or a command on the same workdir) is refused with
    :class:`~corevla.errors.StoreOwnedError` naming the first. A PostgreSQL database
    (``db``) has no single owner: every replica opens it.

    Args:
        path: the SQLite file (created with its folder when missing, unless ``create`` is off);
            ignored when ``db`` is given.
        lease_s: visibility timeout of a claim [s].
        max_attempts: claims before an item goes to the dead letters.
        budgets: answers allowed per round per worker kind (missing or None: unlimited).
        takeover_before_s: how long before the failure a claim asks workers to take over [s].
        verifier: re-simulates an answer (raises :class:`AnswerRejected`); None accepts any
            answer whose lease and report match.
        create: create a missing database; without it a missing one is a :class:`NotFoundError`.
        db: an open shared database (:class:`corevla.sql.PostgresDatabase` of :data:`SCHEMA`)
            instead of the SQLite file; the store closes it.

    Example:
        >>> q = QueueStore(tmp_path / "queue.db")                      # doctest: +SKIP
        >>> q.submit(report).created
        True
    """

    def __init__(self, path: str | Path | None = None, *, lease_s: float = 60.0, max_attempts: int = 3,
                 budgets: dict[str, int | None] | None = None, takeover_before_s: float = 3.0,
                 verifier: Verifier | None = None, create: bool = True, db: Database | None = None) -> None:
        self.path = Path(path) if path is not None and db is None else None
        self.lease_s, self.max_attempts = float(lease_s), int(max_attempts)
        self.budgets = {str(k): int(v) for k, v in (budgets or {}).items() if v is not None}
        self.takeover_before_s = float(takeover_before_s)
        self.verifier = verifier
        self._lock = threading.RLock()
        self._owner = None
        if db is not None:
            self.db = db
        else:
            if self.path is None:
                raise BadInputError("QueueStore: give the SQLite file's path or an open database")
            if not create and not self.path.exists():  # say so before taking a lock beside nothing
                raise NotFoundError("takeover queue database", str(self.path),
                                    message=f"no takeover queue database at {self.path}; run `corevla run` first, "
                                            "or give --connect ENDPOINT of a running queue service")
            self._owner = OwnerLock(self.path, what="takeover queue",
                                    hint="Talk to the running service with --connect ENDPOINT instead")
            try:
                self.db = SqliteDatabase(self.path, SCHEMA, create=create)
            except BaseException:
                self._owner.release()
                raise
        self.where = self.db.where
        self._closed = False
        if self.db.dialect == "sqlite":  # a file from before the bank: its tables, added in place
            with self.db.tx() as db:
                for stmt in _BANK_SQLITE.split(";\n"):
                    if stmt.strip():
                        db.execute(stmt)
        self._load_counts()

    # -- plumbing --------------------------------------------------------------------------
    def _tx(self, *locks: str):
        return self.db.tx(locks)

    def _q(self, sql: str, args: tuple = ()) -> list[tuple]:
        return self.db.query(sql, args)

    def _event(self, db, item_id: str, state: ItemState, at: float, worker: str | None = None,
               detail: str = "") -> None:
        db.execute("INSERT INTO events (item_id, state, at, worker, detail) VALUES (?, ?, ?, ?, ?)",
                   (item_id, state.value, at, worker, detail))

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self.db.close()
                if self._owner is not None:
                    self._owner.release()

    def __enter__(self) -> QueueStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def round(self) -> int:
        return int(self._q("SELECT value FROM meta WHERE key='round'")[0][0])

    # -- submit ----------------------------------------------------------------------------
    def _load_counts(self) -> None:
        """The priority's counts, kept in memory by a single owner (a shared database counts
        in the submit transaction instead)."""
        if self.db.shared:
            return
        with self._lock:
            self._families = dict(self._q("SELECT family, COUNT(*) FROM items GROUP BY family"))
            self._clusters = dict(self._q("SELECT cluster, COUNT(*) FROM items GROUP BY cluster"))

    def _take_counts(self, db, family: str, cluster: str) -> tuple[int, int]:
        """The items of ``family`` and of ``cluster`` submitted before this new one, counted
        in: in memory (a single owner), or in the ``counts`` table in the submit's transaction
        (a shared database: one row update each, however long the queue's history)."""
        if not self.db.shared:
            return self._families.get(family, 0), self._clusters.get(cluster, 0)
        return tuple(db.execute("INSERT INTO counts VALUES (?, ?, 1) ON CONFLICT (kind, key) DO UPDATE "
                                "SET n = counts.n + 1 RETURNING n - 1", (kind, key)).fetchone()[0]
                     for kind, key in (("family", family), ("cluster", cluster)))

    def submit_many(self, reports: list[FailureReport]) -> list[SubmitAck]:
        """Commit reports in one transaction (group commit); each ack says whether it was new."""
        try:
            return self._submit_many(reports)
        except BaseException:
            self._load_counts()  # the transaction rolled back: so do the counters
            raise

    def _submit_many(self, reports: list[FailureReport]) -> list[SubmitAck]:
        now = time.time()
        acks = []
        with self._lock, self._tx("queue:submit") as db:
            for report in reports:
                item_id = report.episode_id
                row = db.execute("SELECT state FROM items WHERE id=?", (item_id,)).fetchone()
                if row:
                    acks.append(SubmitAck(item_id=item_id, created=False, state=ItemState(row[0])))
                    continue
                cluster = cluster_of(report)
                fam = report.replay_key.family
                n_family, n_cluster = self._take_counts(db, fam, cluster)
                priority = report.severity + 0.25 / (1 + n_family) + 0.25 / (1 + n_cluster)
                db.execute("INSERT INTO items (id, state, family, reason, severity, priority, cluster, submitted_at, "
                           "updated_at, report) VALUES (?, 'pending', ?, ?, ?, ?, ?, ?, ?, ?)",
                           (item_id, fam, report.reason.value, report.severity, priority, cluster, now, now,
                            report.model_dump_json(by_alias=True)))
                self._event(db, item_id, ItemState.PENDING, now, report.sender, "submitted")
                self._bank_insert(db, BankOutcome(
                    family=fam, seed=report.replay_key.seed, version=report.policy_version,
                    success=_succeeded(report), reason=report.reason.value,
                    driving_score=_score(report.metrics.get("driving_score")), source=BankSource.COLLECTION, at=now),
                    episode_id=item_id)
                acks.append(SubmitAck(item_id=item_id, created=True, state=ItemState.PENDING))
                if not self.db.shared:
                    self._families[fam] = n_family + 1  # later reports of this batch see it
                    self._clusters[cluster] = n_cluster + 1
        return acks

    def submit(self, report: FailureReport) -> SubmitAck:
        return self.submit_many([report])[0]

    # -- the regression bank ------------------------------------------------------------------
    def _bank_insert(self, db, o: BankOutcome, episode_id: str | None = None, case: bool = True) -> tuple[int, int]:
        """Insert an outcome and, with ``case``, its case when new; (cases, outcomes) added."""
        cases = 0
        if episode_id is not None:  # every flagged episode of the case: any of them may be answered
            db.execute("INSERT INTO bank_episodes (episode_id, family, seed) VALUES (?, ?, ?) "
                       "ON CONFLICT (episode_id) DO NOTHING", (episode_id, o.family, o.seed))
        if case:
            cur = db.execute("INSERT INTO bank_cases (family, seed, seed_set, source, first_seen, reason, episode_id) "
                             "VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (family, seed) DO NOTHING",
                             (o.family, o.seed, seed_set_of(o.seed), o.source.value, o.at, o.reason, episode_id))
            cases = max(cur.rowcount, 0)
        cur = db.execute("INSERT INTO bank_outcomes (family, seed, version, success, driving_score, reason, source, at) "
                         "VALUES (?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (family, seed, version) DO NOTHING",
                         (o.family, o.seed, o.version, int(o.success), o.driving_score, o.reason, o.source.value, o.at))
        return cases, max(cur.rowcount, 0)

    def bank_record(self, outcomes: list[BankOutcome], families: Collection[str] | None = None) -> BankAck:
        """Record versions' outcomes on (family, seed) episodes, in one transaction: idempotent by
        (family, seed, version); a failed outcome enters its case when the bank lacks it, a passed
        one is kept only where the bank has the case (what a version passed elsewhere is no case).
        With ``families``, an outcome of another family is refused, naming it, and nothing is written."""
        if families is not None:
            unknown = sorted({o.family for o in outcomes} - set(families))
            if unknown:
                raise BadInputError(f"bank: unknown scenario family {', '.join(map(repr, unknown))}; known: "
                                    f"{', '.join(families)}")
        now = time.time()
        added = [0, 0]
        with self._lock, self._tx("queue:bank") as db:
            for o in outcomes:
                o = o if o.at else o.model_copy(update={"at": now})
                if not o.success:
                    c, n = self._bank_insert(db, o)
                else:
                    known = db.execute("SELECT 1 FROM bank_cases WHERE family=? AND seed=?", (o.family, o.seed)).fetchone()
                    c, n = self._bank_insert(db, o, case=False) if known else (0, 0)
                added[0] += c
                added[1] += n
        return BankAck(cases_added=added[0], outcomes_added=added[1])

    def _bank_rows(self, where: str, args: tuple, limit: int) -> list[BankCase]:
        rows = self._q("SELECT family, seed, seed_set, source, first_seen, reason, episode_id, "
                       "EXISTS (SELECT 1 FROM bank_episodes e JOIN items ON items.id = e.episode_id "
                       "WHERE e.family = bank_cases.family AND e.seed = bank_cases.seed "
                       "AND items.state IN ('answered', 'consumed')) FROM bank_cases" + where
                       + " ORDER BY family, seed LIMIT ?", (*args, int(limit)))
        outcomes: dict[tuple[str, int], tuple[list[str], list[str]]] = {}
        for fam, seed, version, success in self._q(
                "SELECT family, seed, version, success FROM bank_outcomes" + where + " ORDER BY at, version", args):
            outcomes.setdefault((fam, int(seed)), ([], []))[0 if not success else 1].append(version)
        out = []
        for fam, seed, seed_set, source, first_seen, reason, episode_id, answered in rows:
            failed, passed = outcomes.get((fam, int(seed)), ([], []))
            try:
                out.append(BankCase(family=fam, seed=int(seed), seed_set=seed_set, source=source,
                                    first_seen=float(first_seen), reason=reason, episode_id=episode_id,
                                    answered=bool(answered), failed_by=failed, passed_by=passed))
            except (pydantic.ValidationError, TypeError, ValueError) as exc:
                raise IntegrityError(f"{self.where}: bank case {fam}/{seed} is corrupt ({exc}); expected a row "
                                     "written by corevla", self.where) from None
        return out

    def bank_cases(self, family: str | None = None, limit: int = 1000) -> list[BankCase]:
        """The bank's cases (of ``family``), with the versions that failed and passed each."""
        return self._bank_rows(" WHERE family=?" if family else "", (family,) if family else (), limit)

    def bank_case(self, family: str, seed: int) -> BankCase:
        found = self._bank_rows(" WHERE family=? AND seed=?", (family, int(seed)), 1)
        if not found:
            raise NotFoundError("bank case", f"{family}/{seed}",
                                message=f"no bank case {family}/{seed}; `corevla bank ls` lists them")
        return found[0]

    def bank_stats(self) -> BankStats:
        by: dict[str, dict[str, int]] = {}
        for case in self._bank_rows("", (), 10**9):
            row = by.setdefault(case.family, {"cases": 0, "answered": 0})
            row["cases"] += 1
            row["answered"] += int(case.answered)
            row[case.source.value] = row.get(case.source.value, 0) + 1
        outcomes = int(self._q("SELECT COUNT(*) FROM bank_outcomes")[0][0])
        return BankStats(cases=sum(r["cases"] for r in by.values()), outcomes=outcomes, by_family=by)

    # -- claim / lease ---------------------------------------------------------------------
    def claim(self, worker_id: str, kind: WorkerKind, takeover_before_s: float | None = None) -> Claim | None:
        """The highest-priority pending item under a new lease, or None (empty, or budget spent)."""
        now = time.time()
        kind = WorkerKind(kind)
        takeover_before_s = self.takeover_before_s if takeover_before_s is None else float(takeover_before_s)
        budget = self.budgets.get(kind.value)
        # what the budget and the human cluster check count must not change under them: one claim of
        # such a kind at a time (every other claim only takes its row, skipping the locked ones)
        serial = budget is not None or kind == WorkerKind.HUMAN
        with self._tx(*([f"queue:claim:{kind.value}"] if serial else [])) as db:
            if budget is not None:
                round_ = int(db.execute("SELECT value FROM meta WHERE key='round'").fetchone()[0])
                used = db.execute("SELECT COUNT(*) FROM items WHERE answered_kind=? AND answered_round=?",
                                  (kind.value, round_)).fetchone()[0]
                held = db.execute("SELECT COUNT(*) FROM items WHERE state='claimed' AND lease_kind=?",
                                  (kind.value,)).fetchone()[0]
                if used + held >= budget:
                    return None
            sql = "SELECT id, attempts, report FROM items WHERE state='pending'"
            if kind == WorkerKind.HUMAN:
                sql += (" AND cluster NOT IN (SELECT cluster FROM items WHERE (state='claimed' AND lease_kind='human') "
                        "OR answered_kind='human')")
            row = db.execute(sql + " ORDER BY priority DESC, submitted_at LIMIT 1"
                             + self.db.for_update_skip_locked).fetchone()
            if row is None:
                return None
            item_id, attempts, report = row
            lease_id, expires = uuid.uuid4().hex, now + self.lease_s
            db.execute("UPDATE items SET state='claimed', attempts=attempts+1, lease_id=?, lease_worker=?, lease_kind=?, "
                       "lease_expires=?, updated_at=? WHERE id=?",
                       (lease_id, worker_id, kind.value, expires, now, item_id))
            self._event(db, item_id, ItemState.CLAIMED, now, worker_id, f"{kind.value}, attempt {attempts + 1}")
        return Claim(item_id=item_id, lease_id=lease_id, lease_expires=expires, attempts=attempts + 1,
                     report=FailureReport.model_validate_json(report), takeover_before_s=takeover_before_s)

    def _leased(self, db, lease_id: str, now: float) -> tuple[str, str, float]:
        row = db.execute("SELECT id, lease_worker, lease_expires FROM items WHERE state='claimed' AND lease_id=?"
                         + self.db.for_update, (lease_id,)).fetchone()
        if row is None:
            raise LeaseError(f"lease {lease_id!r} is not held: unknown, already answered or released, or expired "
                             "and returned to the queue")
        if row[2] < now:
            raise LeaseError(f"lease {lease_id!r} on item {row[0]} expired {now - row[2]:.1f} s ago")
        return row

    def extend(self, lease_id: str) -> float:
        """Extend a current lease by ``lease_s``; returns the new expiry."""
        now = time.time()
        with self._tx() as db:
            item_id, _, _ = self._leased(db, lease_id, now)
            db.execute("UPDATE items SET lease_expires=?, updated_at=? WHERE id=?", (now + self.lease_s, now, item_id))
        return now + self.lease_s

    def release(self, lease_id: str, reason: str = "released") -> QueueItem:
        """Give an item back (it counts as an attempt)."""
        now = time.time()
        with self._tx() as db:
            item_id, worker, _ = self._leased(db, lease_id, now)
            self._return(db, item_id, worker, f"released by {worker}: {reason}", now)
        return self.show(item_id)

    def reject(self, lease_id: str, reason: str) -> QueueItem:
        """A worker marks the report as bad: the item goes to the dead letters with the reason."""
        now = time.time()
        with self._tx() as db:
            item_id, worker, _ = self._leased(db, lease_id, now)
            why = f"rejected by {worker}: {reason}"
            db.execute("UPDATE items SET state='dead', dead_reason=?, lease_id=NULL, lease_expires=NULL, updated_at=? "
                       "WHERE id=?", (why, now, item_id))
            self._event(db, item_id, ItemState.DEAD, now, worker, why)
        return self.show(item_id)

    def _return(self, db, item_id: str, worker: str | None, why: str, now: float) -> None:
        attempts = db.execute("SELECT attempts FROM items WHERE id=?", (item_id,)).fetchone()[0]
        if attempts >= self.max_attempts:
            # every earlier return is in the item's events: the dead letter names them all
            earlier = [d for (d,) in db.execute("SELECT detail FROM events WHERE item_id=? AND state='pending' "
                                                "AND detail != 'submitted' ORDER BY seq", (item_id,))]
            db.execute("UPDATE items SET state='dead', dead_reason=?, lease_id=NULL, lease_expires=NULL, updated_at=? "
                       "WHERE id=?", (f"{attempts} attempts: {'; '.join([*earlier, why])}", now, item_id))
            self._event(db, item_id, ItemState.DEAD, now, worker, f"max attempts ({attempts}); {why}")
        else:
            db.execute("UPDATE items SET state='pending', lease_id=NULL, lease_worker=NULL, lease_kind=NULL, "
                       "lease_expires=NULL, updated_at=? WHERE id=?", (now, item_id))
            self._event(db, item_id, ItemState.PENDING, now, worker, why)

    def sweep(self, now: float | None = None) -> list[str]:
        """Return every expired lease's item to pending (or the dead letters); returns their ids."""
        now = time.time() if now is None else now
        with self._tx() as db:
            if not db.try_lock("queue:sweep"):  # another replica sweeps this round
                return []
            rows = db.execute("SELECT id, lease_worker FROM items WHERE state='claimed' AND lease_expires<?"
                              + self.db.for_update_skip_locked, (now,)).fetchall()
            for item_id, worker in rows:
                self._return(db, item_id, worker, f"lease of {worker} expired", now)
        if rows:
            log.info("sweeper returned %d expired lease(s)", len(rows))
        return [r[0] for r in rows]

    # -- answer ----------------------------------------------------------------------------
    def answer(self, record: TakeoverRecord) -> QueueItem:
        """Validate and commit a worker's answer.

        The lease must be current; the record must answer the claimed report; the verifier
        (re-simulation) must accept it. Verification runs outside the database lock.
        """
        now = time.time()
        rows = self._q("SELECT id, report FROM items WHERE state='claimed' AND lease_id=?", (record.lease_id,))
        row = rows[0] if rows else None
        if row is None:
            again = self._answered_under(record)
            if again is not None:  # a retried answer (the reply to the first was lost): the same result
                return again
            raise LeaseError(f"answer for lease {record.lease_id!r}: no item is claimed under it (unknown, expired and "
                             "returned, or already answered)")
        item_id, report_json = row
        if record.episode_id != item_id:
            raise AnswerRejected(f"answer names episode {record.episode_id}, but lease {record.lease_id} holds {item_id}")
        stored = FailureReport.model_validate_json(report_json)
        if not record.answers(stored):
            raise AnswerRejected(f"answer for {item_id}: it names report SHA-256 {record.report_sha256[:12]}…, not the "
                                 "report that was claimed")
        if self.verifier is not None:
            self.verifier(record, stored)
        with self._tx() as db:
            self._leased(db, record.lease_id, time.time())  # still ours after the (slow) verification
            round_ = int(db.execute("SELECT value FROM meta WHERE key='round'").fetchone()[0])
            db.execute("UPDATE items SET state='answered', record=?, answered_kind=?, answered_round=?, lease_id=NULL, "
                       "lease_expires=NULL, updated_at=? WHERE id=?",
                       (record.model_dump_json(by_alias=True), record.worker_kind.value, round_, now, item_id))
            detail = record.outcome.value + ("" if record.outcome == TakeoverOutcome.RECOVERED
                                             else f": {record.outcome_reason}")
            self._event(db, item_id, ItemState.ANSWERED, now, record.worker_id, detail)
        return self.show(item_id)

    def _answered_under(self, record: TakeoverRecord) -> QueueItem | None:
        """The item ``record`` answers when this very record was already committed (a retry)."""
        rows = self._q("SELECT state, record FROM items WHERE id=?", (record.episode_id,))
        row = rows[0] if rows else None
        if row is None or row[0] not in (ItemState.ANSWERED.value, ItemState.CONSUMED.value) or not row[1]:
            return None
        if json.loads(row[1]) != json.loads(record.model_dump_json(by_alias=True)):
            return None  # another answer under a spent lease: refused
        return self.show(record.episode_id)

    def answered(self, limit: int = 100, after: str | None = None) -> TakeoverPage:
        """A page of answered takeovers (report and record), highest priority first.

        ``after`` is the ``next`` cursor of the previous page (keyset pagination on priority,
        submission time and id: an item answered meanwhile never shifts a page).
        """
        sql = "SELECT priority, submitted_at, id, report, record FROM items WHERE state='answered'"
        args: tuple = ()
        if after is not None:
            try:
                p, t, i = json.loads(after)
                p, t, i = float(p), float(t), str(i)
            except (ValueError, TypeError) as exc:
                raise BadInputError(f"answered: cursor {after!r} is not one this queue gave out ({exc})") from None
            sql += " AND (priority < ? OR (priority = ? AND (submitted_at > ? OR (submitted_at = ? AND id > ?))))"
            args = (p, p, t, t, i)
        rows = self._q(sql + " ORDER BY priority DESC, submitted_at, id LIMIT ?", (*args, int(limit) + 1))
        more = len(rows) > limit
        rows = rows[:limit]
        items = [AnsweredTakeover(report=FailureReport.model_validate_json(r[3]),
                                  record=TakeoverRecord.model_validate_json(r[4])) for r in rows]
        nxt = json.dumps([rows[-1][0], rows[-1][1], rows[-1][2]]) if more and rows else None
        return TakeoverPage(items=items, next=nxt)

    def consume(self, ids: list[str], round_: int) -> ConsumeResult:
        """Mark answered items as used by learner round ``round_``; the queue's round moves past it.

        Items that are not answered (unknown, or in another state) are skipped, each with why.
        """
        now = time.time()
        done, skipped = [], {}
        with self._tx() as db:
            if self.db.for_update:  # lock the rows in one order: two consumers never wait on each other in a cycle
                for item_id in sorted(set(ids)):
                    db.execute("SELECT 1 FROM items WHERE id=?" + self.db.for_update, (item_id,))
            for item_id in ids:
                row = db.execute("SELECT state FROM items WHERE id=?", (item_id,)).fetchone()
                if row is None or row[0] != ItemState.ANSWERED.value:
                    skipped[item_id] = "unknown item" if row is None else f"{row[0]}, not answered"
                    continue
                db.execute("UPDATE items SET state='consumed', consumed_round=?, updated_at=? WHERE id=?",
                           (round_, now, item_id))
                self._event(db, item_id, ItemState.CONSUMED, now, None, f"round {round_}")
                done.append(item_id)
            if done:
                db.execute("UPDATE meta SET value=? WHERE key='round' AND CAST(value AS INTEGER) <= ?",
                           (str(round_ + 1), round_))
        return ConsumeResult(consumed=done, skipped=skipped)

    # -- queries ---------------------------------------------------------------------------
    _COLS = ("id, state, family, reason, severity, priority, cluster, attempts, submitted_at, updated_at, "
             "lease_worker, lease_expires, consumed_round, dead_reason")

    def _item(self, row, full: bool = False) -> QueueItem:
        doc = dict(zip([c.strip() for c in self._COLS.split(",")], row[:14]))
        if full:
            doc["history"] = [{"state": s, "at": at, "worker": w, "detail": d} for s, at, w, d in self._q(
                "SELECT state, at, worker, detail FROM events WHERE item_id=? ORDER BY seq", (doc["id"],))]
            doc["report"] = json.loads(row[14])
            doc["record"] = json.loads(row[15]) if row[15] else None
        return QueueItem.model_validate(doc)

    def show(self, item_id: str) -> QueueItem:
        rows = self._q(f"SELECT {self._COLS}, report, record FROM items WHERE id=?", (item_id,))
        if not rows:
            ids = [r[0] for r in self._q("SELECT id FROM items ORDER BY submitted_at DESC LIMIT 1000")]
            raise NotFoundError("item", item_id, ids, hint=None if ids else "; the queue is empty")
        return self._item(rows[0], full=True)

    def ls(self, state: ItemState | None = None, limit: int = 100) -> list[QueueItem]:
        """Items (without their report and record), highest priority first."""
        sql = f"SELECT {self._COLS} FROM items"
        args: tuple = ()
        if state is not None:
            sql += " WHERE state=?"
            args = (state.value,)
        rows = self._q(sql + " ORDER BY priority DESC, submitted_at, id LIMIT ?", (*args, limit))
        return [self._item(r) for r in rows]

    def stats(self, window_s: float = 600.0) -> QueueStats:
        now = time.time()
        depth = {s.value: 0 for s in ItemState}
        depth.update(dict(self._q("SELECT state, COUNT(*) FROM items GROUP BY state")))
        oldest = self._q("SELECT MIN(submitted_at) FROM items WHERE state='pending'")[0][0]
        per_kind = dict(self._q(
            "SELECT i.answered_kind, COUNT(*) FROM events e JOIN items i ON i.id=e.item_id "
            "WHERE e.state='answered' AND e.at>=? GROUP BY i.answered_kind", (now - window_s,)))
        by_family = {f: dict(zip(("pending", "answered", "dead"), c)) for f, *c in self._q(
            "SELECT family, SUM(CASE WHEN state='pending' THEN 1 ELSE 0 END), "
            "SUM(CASE WHEN state IN ('answered', 'consumed') THEN 1 ELSE 0 END), "
            "SUM(CASE WHEN state='dead' THEN 1 ELSE 0 END) FROM items GROUP BY family")}
        clusters = self._q("SELECT COUNT(DISTINCT cluster) FROM items")[0][0]
        minutes = window_s / 60.0
        return QueueStats(depth=depth, oldest_pending_age_s=(now - oldest) if oldest else None,
                          answers_per_minute={k: round(v / minutes, 3) for k, v in per_kind.items()},
                          window_s=window_s, round=self.round, clusters=clusters,
                          by_family={f: {k: int(v or 0) for k, v in c.items()} for f, c in by_family.items()},
                          budgets=self.budgets)
