"""The regression bank on both databases: it grows with every flagged episode in the transaction
that queues it, keeps which versions failed and passed each case, survives a reopen, and refuses
bad input without writing anything."""

from __future__ import annotations

import pytest

from corevla.bank import BankOutcome, BankSource, seed_set_of
from corevla.config import CorevlaConfig
from corevla.episode.rollout import run_episode
from corevla.errors import BadInputError, IntegrityError, NotFoundError
from corevla.policy.builtin import make_policy
from corevla.scenarios import ScenarioSuite
from corevla.takeover import WorkerKind
from takeover.queue_store import SCHEMA, QueueStore
from tests.test_takeover import record_for


@pytest.fixture(scope="module")
def failure():
    """A real failure: idm crashes in cut-in, collection seed 0."""
    res = run_episode(ScenarioSuite.default().get("cut-in"), 0, make_policy("idm"), CorevlaConfig().detectors)
    assert res.failure_report is not None and not res.success
    return res.failure_report


def _report(failure, i: int, seed: int):
    key = failure.replay_key.model_copy(update={"seed": seed})
    return failure.model_copy(update={"episode_id": f"bank-{i:05d}", "replay_key": key})


@pytest.fixture(params=["sqlite", "postgres"])
def opener(request, tmp_path):
    """Opens the store (again) on the same database: a SQLite file, or a fresh PostgreSQL schema."""
    if request.param == "sqlite":
        yield lambda: QueueStore(tmp_path / "queue.db")
    else:
        schema = request.getfixturevalue("pg_schema")
        yield lambda: QueueStore(db=schema.open(SCHEMA))


def test_every_flagged_episode_enters_the_bank_and_stays(opener, failure):
    with opener() as q:
        acks = q.submit_many([_report(failure, i, seed) for i, seed in enumerate((0, 7, 1_000_003))])
        assert all(a.created for a in acks)
        q.submit(_report(failure, 0, 0))  # a resubmission: nothing new
        cases = q.bank_cases()
        assert [(c.family, c.seed, c.seed_set) for c in cases] == [
            ("cut-in", 0, "collection"), ("cut-in", 7, "collection"), ("cut-in", 1_000_003, "gate")]
        assert all(c.source is BankSource.COLLECTION and c.failed_by == ["idm"] and c.passed_by == [] for c in cases)
        assert cases[0].reason == "collision" and cases[0].episode_id == "bank-00000" and not cases[0].answered
    with opener() as q:  # reopened: the bank is durable, as the queue is
        assert q.bank_stats().cases == 3 and q.bank_stats().outcomes == 3
        assert q.bank_case("cut-in", 7).failed_by == ["idm"]


def test_later_versions_record_what_they_failed_and_passed(opener, failure):
    with opener() as q:
        q.submit(_report(failure, 1, 5))
        ack = q.bank_record([
            BankOutcome(family="cut-in", seed=5, version="policy@v2", success=True, driving_score=1.0,
                        source=BankSource.GATE),  # a fix
            BankOutcome(family="hard-brake", seed=1_000_010, version="policy@v2", success=False, reason="collision",
                        driving_score=0.4, source=BankSource.GATE),  # a new case, from a gate
            BankOutcome(family="hard-brake", seed=1_000_011, version="policy@v2", success=True,
                        source=BankSource.GATE),  # passed where the bank has no case: not kept
        ])
        assert (ack.cases_added, ack.outcomes_added) == (1, 2)
        again = q.bank_record([BankOutcome(family="cut-in", seed=5, version="policy@v2", success=True,
                                           source=BankSource.GATE)])
        assert (again.cases_added, again.outcomes_added) == (0, 0)  # idempotent by (family, seed, version)
        fixed = q.bank_case("cut-in", 5)
        assert fixed.failed_by == ["idm"] and fixed.passed_by == ["policy@v2"]
        new = q.bank_case("hard-brake", 1_000_010)
        assert new.source is BankSource.GATE and new.seed_set == "gate" and new.failed_by == ["policy@v2"]
        stats = q.bank_stats()
        assert stats.by_family == {"cut-in": {"cases": 1, "answered": 0, "collection": 1},
                                   "hard-brake": {"cases": 1, "answered": 0, "gate": 1}}
        assert [c.seed for c in q.bank_cases("hard-brake")] == [1_000_010]


def test_an_answered_takeover_marks_its_case(opener, failure):
    with opener() as q:
        q.submit(_report(failure, 2, 9))
        q.submit(_report(failure, 12, 9))  # the same case flagged again, by a later episode
        assert not q.bank_case("cut-in", 9).answered
        first = q.claim("w", WorkerKind.ORACLE)
        second = q.claim("w2", WorkerKind.ORACLE)
        answered = second if second.item_id == "bank-00012" else first
        q.answer(record_for(answered))  # the later episode's answer marks the case
        assert q.bank_case("cut-in", 9).answered and q.bank_case("cut-in", 9).episode_id == "bank-00002"
        assert q.bank_stats().by_family["cut-in"]["answered"] == 1


def test_bad_bank_input_is_refused_and_changes_nothing(opener, failure):
    with opener() as q:
        q.submit(_report(failure, 3, 11))
        before = q.bank_stats()
        with pytest.raises(BadInputError, match="unknown scenario family 'nowhere'"):
            q.bank_record([BankOutcome(family="cut-in", seed=12, version="v", success=False, source=BankSource.BENCH),
                           BankOutcome(family="nowhere", seed=1, version="v", success=False, source=BankSource.BENCH)],
                          families=ScenarioSuite.default().names())
        assert q.bank_stats() == before  # the good outcome beside it was not written either
        with pytest.raises(NotFoundError, match="no bank case cut-in/12"):
            q.bank_case("cut-in", 12)
        with pytest.raises(ValueError):
            BankOutcome(family="cut-in", seed=-1, version="v", success=False, source=BankSource.BENCH)
        with q.db.tx() as tx:  # a row no corevla wrote
            tx.execute("UPDATE bank_cases SET source='bogus' WHERE family='cut-in' AND seed=11")
        with pytest.raises(IntegrityError, match="bank case cut-in/11 is corrupt"):
            q.bank_cases()


def test_a_queue_file_from_before_the_bank_gets_its_tables(tmp_path, failure):
    with QueueStore(tmp_path / "queue.db") as q:
        q.submit(_report(failure, 4, 13))
        with q.db.tx() as tx:  # as an older corevla left it
            tx.execute("DROP TABLE bank_outcomes")
            tx.execute("DROP TABLE bank_cases")
            tx.execute("DROP TABLE bank_episodes")
    with QueueStore(tmp_path / "queue.db") as q:
        assert q.bank_stats().cases == 0  # the tables are back, empty: the bank starts now
        q.submit(_report(failure, 5, 14))
        assert [c.seed for c in q.bank_cases()] == [14]
    assert seed_set_of(2_000_001) == "report" and seed_set_of(5_000_000) == "other"


def test_the_bank_over_zenoh_and_on_the_command_line(tmp_path, failure, cli):
    """The queue service serves the bank (refusing a family it does not know, and serving on), and
    ``corevla bank ls|show|stats`` read it from the workdir."""
    from corevla.queue_client import QueueClient
    from corevla.transport import Keys, free_port, open_session
    from takeover.service import QueueService

    wd = tmp_path / "wd"
    store = QueueStore(wd / "queue" / "queue.db")
    endpoint, keys = f"tcp/127.0.0.1:{free_port()}", Keys("corevla", f"b{free_port()}")
    server = open_session("router", listen=[endpoint])
    svc = QueueService(store, server, keys, families=ScenarioSuite.default().names())
    session = open_session("client", connect=[endpoint])
    try:
        client = QueueClient(session, keys)
        client.wait_ready(20)
        client.submit(_report(failure, 6, 21))
        ack = client.bank_record([BankOutcome(family="cut-in", seed=21, version="policy@v2", success=True,
                                              driving_score=1.0, source=BankSource.GATE)])
        assert ack.outcomes_added == 1
        with pytest.raises(BadInputError, match="unknown scenario family 'nowhere'"):
            client.bank_record([BankOutcome(family="nowhere", seed=1, version="v", success=False,
                                            source=BankSource.BENCH)])
        case = client.bank_case("cut-in", 21)  # still serving
        assert case.failed_by == ["idm"] and case.passed_by == ["policy@v2"]
        assert [c.seed for c in client.bank_cases("cut-in")] == [21] and client.bank_stats().cases == 1
    finally:
        session.close()
        svc.close()
        server.close()
        store.close()
    import json

    r = cli("bank", "ls", "--workdir", wd, "--json")
    assert r.returncode == 0, r.stderr
    assert [(c["family"], c["seed"], c["passed_by"]) for c in json.loads(r.stdout)] == [("cut-in", 21, ["policy@v2"])]
    r = cli("bank", "show", "cut-in", "21", "--workdir", wd)
    assert r.returncode == 0 and "failed by: idm" in r.stdout and "passed by: policy@v2" in r.stdout, r.stderr
    r = cli("bank", "stats", "--workdir", wd)
    assert r.returncode == 0 and "1 case(s), 2 outcome(s)" in r.stdout and "cut-in: 1 (collection 1)" in r.stdout
    r = cli("bank", "show", "cut-in", "99", "--workdir", wd)
    assert r.returncode != 0 and "no bank case cut-in/99" in r.stderr
    r = cli("bank", "ls", "--family", "nowhere", "--workdir", wd)
    assert r.returncode == 2 and "unknown scenario family 'nowhere'" in " ".join(r.stderr.split())


def test_a_benchmark_puts_what_it_fails_in_the_bank(tmp_path, cli):
    """``corevla bench`` on a workdir with a queue: every episode the policy failed is a bank case
    (source bench); with ``--no-bank`` the same run leaves the bank as it was."""
    import json

    QueueStore(tmp_path / "queue" / "queue.db").close()
    args = ("bench", "idm", "--family", "cut-in", "--seeds", "4", "--json", "--workdir", tmp_path,
            "--set", "learner.processes=1")
    quiet = cli(*args, "--no-bank", timeout=300)
    assert quiet.returncode == 0, quiet.stderr
    with QueueStore(tmp_path / "queue" / "queue.db") as q:
        assert q.bank_cases() == []
    r = cli(*args, timeout=300)
    assert r.returncode == 0, r.stderr
    failed = 4 - json.loads(r.stdout)["table"]["cut-in"]["successes"]
    assert failed >= 1  # idm, the demonstrator, is cut off in most cut-in episodes
    with QueueStore(tmp_path / "queue" / "queue.db") as q:
        cases = q.bank_cases("cut-in")
    assert len(cases) == failed and all(c.source is BankSource.BENCH and c.failed_by == ["idm"] for c in cases)
    assert all(c.seed_set == "gate" for c in cases)
