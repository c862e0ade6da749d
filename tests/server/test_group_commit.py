"""Group commit: concurrent submissions to one library applied in one transaction, each decided as if alone."""

from __future__ import annotations

import asyncio
import re
import threading

import numpy as np
import pytest

from assetbridge.schemas import Admission, AssetSubmission, LibraryCreate, LibraryUpdate, SpecMismatch
from assetbridge.server.auth import Principal
from assetbridge.server.db import open_database
from assetbridge.server.errors import RateLimited, ServiceError
from assetbridge.server.group_commit import GroupCommit, Ticket
from assetbridge.server.schema_version import ensure_schema
from assetbridge.server.service import LibraryService, Submission, submission_hash
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body

ADMIN = Principal("admin-key", "admin", None)
AGENT = Principal("agent-key", "agent", None)
entered = threading.Event()  # set by a test's apply when a batch starts


# ---- the combiner itself ------------------------------------------------------------


def _queue_behind_a_held_batch(commit: GroupCommit, release: threading.Event, waiting: int) -> list:
    """One submission whose batch blocks until release; `waiting` more queue behind it meanwhile.
    The apply under test sets `entered` when a batch starts."""

    async def scenario() -> list:
        async def call(i: int):
            try:
                return await commit.submit("lib", i)
            except Exception as exc:  # the test reads errors from the results
                return exc

        first = asyncio.create_task(call(0))
        while not entered.is_set():  # the first batch is inside apply, in a worker thread
            await asyncio.sleep(0.001)
        others = [asyncio.create_task(call(i)) for i in range(1, waiting + 1)]
        await asyncio.sleep(0.01)  # all of them queued
        release.set()
        return list(await asyncio.wait_for(asyncio.gather(first, *others), 10))

    entered.clear()
    return asyncio.run(scenario())


def test_waiting_callers_go_in_one_batch_and_each_gets_its_own_answer():
    release, sizes = threading.Event(), []

    def apply(key: str, tickets: list[Ticket]) -> None:
        entered.set()
        release.wait(10)
        sizes.append(len(tickets))
        for t in tickets:
            t.resolve(t.payload * 10)

    commit = GroupCommit(apply)
    results = _queue_behind_a_held_batch(commit, release, waiting=6)
    assert results == [i * 10 for i in range(7)]
    assert sizes == [1, 6] and commit.batches == 2 and commit.items == 7
    assert commit._queues == {}  # nothing left behind


def test_batches_are_capped_and_applied_in_queue_order():
    release, batches = threading.Event(), []

    def apply(key: str, tickets: list[Ticket]) -> None:
        entered.set()
        release.wait(10)
        batches.append([t.payload for t in tickets])
        for t in tickets:
            t.resolve(t.payload)

    commit = GroupCommit(apply, max_batch=2)
    results = _queue_behind_a_held_batch(commit, release, waiting=5)
    assert results == list(range(6))
    assert batches == [[0], [1, 2], [3, 4], [5]]


def test_a_failing_batch_fails_only_its_own_callers():
    release, calls = threading.Event(), []

    def apply(key: str, tickets: list[Ticket]) -> None:
        entered.set()
        release.wait(10)
        calls.append(len(tickets))
        if len(calls) == 1:
            raise OSError("the database went away")
        for t in tickets:
            t.resolve("ok")

    commit = GroupCommit(apply)
    results = _queue_behind_a_held_batch(commit, release, waiting=3)
    assert isinstance(results[0], OSError)
    assert results[1:] == ["ok"] * 3


def test_an_apply_that_settles_nothing_is_an_error_not_a_hang():
    commit = GroupCommit(lambda key, tickets: None)
    with pytest.raises(RuntimeError, match="without settling"):
        asyncio.run(commit.submit("lib", 1))
    with pytest.raises(ValueError, match="max_batch"):
        GroupCommit(lambda key, tickets: None, max_batch=0)


# ---- the service's batches: the same decisions as one at a time ----------------------


@pytest.fixture
def service(database_url):
    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    yield LibraryService(db)
    db.dispose()


def _library(service: LibraryService, name: str, k_max: int = 4) -> None:
    service.create_library(LibraryCreate(name=name, feature_space="test@1", dim=8, prompt_len=2, k_max=k_max), ADMIN)
    service.update_library(
        name, LibraryUpdate(admission=Admission(max_prompt_norm=50.0, submit_rate_per_minute=3)), ADMIN
    )


def _mixed_submissions() -> list[tuple[dict, str | None, Principal]]:
    """Bodies that add, merge, replay, conflict, mismatch, get refused and get rate limited."""
    rng = np.random.default_rng(7)
    plain = [asset_body(rng) for _ in range(8)]
    huge = asset_body(rng, prompt=(np.ones((2, 8)) * 100).tolist())
    wrong = asset_body(rng, prompt=np.zeros((3, 8)).tolist())
    return [
        (plain[0], None, ADMIN),
        (plain[1], "key-a", ADMIN),
        (plain[1], "key-a", ADMIN),  # replay of the one before, in the same batch
        (plain[2], "key-a", ADMIN),  # the same key with another body: conflict
        (wrong, None, ADMIN),  # spec mismatch
        (huge, None, ADMIN),  # refused by admission (prompt norm), recorded
        (plain[3], None, ADMIN),
        (plain[4], None, ADMIN),  # the library is full (k_max 4): merges from here on
        (plain[5], None, AGENT),
        (plain[6], None, AGENT),
        (huge, None, AGENT),  # refused, and counts towards the agent's rate
        (plain[7], None, AGENT),  # the fourth in a minute: 429
        (plain[0], None, ADMIN),
    ]


def _described(outcome, library: str) -> tuple:
    if isinstance(outcome, ServiceError | SpecMismatch):
        # a rate limit's "retry after N s" counts down the wall clock between the two runs (59 or 60 under load)
        text = re.sub(r"retry after \d+ s", "retry after N s", str(outcome).replace(repr(library), "LIBRARY"))
        return (type(outcome).__name__, text)
    response, action = outcome
    asset = response["asset"]
    return (action, response["library_version"], asset["count"], round(asset["uncertainty"], 9))


def _state(service: LibraryService, name: str) -> tuple:
    page = service.list_assets(name, None, 100, True, "b64")
    assets = [(a.count, a.uncertainty, a.prompt.array.tobytes(), a.mean.array.tobytes()) for a in page.items]
    events = service.events(name, None, 500).items
    library = service.get_library(name)
    return assets, [e.kind for e in events], library.size, library.submissions, library.version


def test_a_batch_decides_each_submission_as_if_it_came_alone(service):
    """The same mixed sequence into two equal libraries: one submission per commit, and all in one batch."""
    _library(service, "alone")
    _library(service, "together")
    items = _mixed_submissions()
    alone = []
    for body, key, actor in items:
        try:
            alone.append(service.submit("alone", AssetSubmission.model_validate(body), key, actor))
        except (ServiceError, SpecMismatch) as exc:
            alone.append(exc)
    tickets = []
    for body, key, actor in items:
        submission = AssetSubmission.model_validate(body)
        tickets.append(Ticket(Submission(submission, key, submission_hash(submission) if key else "", actor)))
    service._commit_submissions("together", tickets)
    together = []
    for ticket in tickets:
        try:
            together.append(ticket.outcome())
        except (ServiceError, SpecMismatch) as exc:
            together.append(exc)
    assert [_described(o, "together") for o in together] == [_described(o, "alone") for o in alone]
    assert isinstance(alone[11], RateLimited)
    assert [o[1] for o in alone if isinstance(o, tuple)].count("merged") >= 3
    assert _state(service, "together") == _state(service, "alone")


def test_statistics_held_between_batches_follow_other_writers(database_url, service):
    """A second process (another service on the same database) fills the library: the first one's
    held statistics are stale and its next submission must merge, not add past k_max."""
    other_db = open_database(Settings(database_url=database_url))
    other = LibraryService(other_db)
    try:
        service.create_library(
            LibraryCreate(name="shared", feature_space="test@1", dim=8, prompt_len=2, k_max=3), ADMIN
        )
        rng = np.random.default_rng(3)

        def submit(svc: LibraryService) -> str:
            return svc.submit("shared", AssetSubmission.model_validate(asset_body(rng)), None, ADMIN)[1]

        assert [submit(service), submit(service)] == ["added", "added"]  # this process holds 2 assets
        assert submit(other) == "added"  # the library is full now
        assert submit(service) == "merged"
        service.delete_asset("shared", service.list_assets("shared", None, 10, False, "b64").items[0].id, ADMIN)
        assert submit(other) == "added"  # back to the budget after the delete
        assert submit(service) == "merged"
        library = service.get_library("shared")
        assert library.size == 3 and library.submissions == 6
    finally:
        other_db.dispose()


def test_this_processs_submissions_reach_its_bridge_cache_without_a_reload(service):
    """After a submission the cached library is carried forward (core.Library.applied), not read
    again: the next bridge finds the new version in the cache, equal to a fresh load."""
    import sqlalchemy

    from assetbridge.server import storage

    service.create_library(LibraryCreate(name="warm", feature_space="test@1", dim=8, prompt_len=2, k_max=5), ADMIN)
    rng = np.random.default_rng(5)
    for _ in range(3):
        service.submit("warm", AssetSubmission.model_validate(asset_body(rng)), None, ADMIN)
    old = service.cached_library("warm")
    target = np.concatenate([rng.normal(size=8), rng.uniform(0.5, 1.5, size=8)])
    old.bridge(target)
    version = old.version
    loads = []

    def count(conn, cursor, statement, parameters, context, executemany):
        if "FROM assets" in statement and "assets.prompt" in statement:
            loads.append(statement)

    sqlalchemy.event.listen(service.db.read_engine, "before_cursor_execute", count)
    actions = [
        service.submit("warm", AssetSubmission.model_validate(asset_body(rng)), key, ADMIN)[1]
        for key in (None, "k1", None, None, "k2")
    ]
    carried = service.cached_library("warm")
    sqlalchemy.event.remove(service.db.read_engine, "before_cursor_execute", count)
    assert actions == ["added", "added", "merged", "merged", "merged"]
    assert loads == []  # no read of the assets: the cache was carried forward
    assert old.version == version and old.size == 3  # bridges running on the old copy saw nothing change
    with service.db.read() as session:
        fresh = storage.load_library(session, storage.get_library(session, "warm"))
    assert (carried.version, carried.submissions, carried.size) == (fresh.version, fresh.submissions, 5)
    assert carried.version == version + 5
    for a, b in zip(carried.assets, fresh.assets, strict=True):
        assert (a.id, a.count, a.uncertainty, a.agent_id) == (b.id, b.count, b.uncertainty, b.agent_id)
        assert np.array_equal(a.prompt, b.prompt) and np.array_equal(a.stats, b.stats)
    x, y = carried.bridge(target), fresh.bridge(target)
    assert x.weights.keys() == y.weights.keys()
    np.testing.assert_allclose(x.weight_vector, y.weight_vector, atol=1e-9)
    np.testing.assert_allclose(x.prompt, y.prompt, atol=1e-6)


# ---- a submission commits whole or not at all, wherever it fails -----------------------


class Injected(RuntimeError):
    """The failure a test injects into one step of one submission's write."""


# (the module or class, the attribute, the index in _mixed_submissions() of a submission whose path calls it)
_DECIDE, _WRITE = "decide", "write"
FAULTS = [
    ("AssetSubmission", "check_spec", 0, _DECIDE),
    ("Answers", "replay", 1, _DECIDE),
    ("submissions", "utcnow", 0, _DECIDE),
    ("Windows", "check", 8, _DECIDE),
    ("submissions", "admission_refusal", 0, _DECIDE),
    ("Events", "row", 5, _DECIDE),  # a refusal's record
    ("submissions", "new_asset_id", 0, _DECIDE),
    ("budget", "merge_target", 0, _DECIDE),
    ("budget", "merge_into", 12, _DECIDE),  # a merge into a full library
    ("BudgetPass", "plan", 7, _DECIDE),
    ("BudgetPass", "submitted", 1, _DECIDE),
    ("submissions", "asset_meta", 0, _DECIDE),
    ("SubmitResponse", "model_dump", 12, _DECIDE),
    ("Placement", "asset", 0, _DECIDE),
    ("BudgetPass", "apply_submitted", 0, _WRITE),
    ("BudgetPass", "apply", 12, _WRITE),
    ("HeldStats", "append", 6, _WRITE),
    ("Answers", "remember", 1, _WRITE),
    ("Windows", "count", 9, _WRITE),
]


def _fault_target(where: str):
    from assetbridge.schemas import SubmitResponse
    from assetbridge.server.service import budget, events, idempotency, rate, submissions

    return {
        "submissions": submissions,
        "budget": budget,
        "AssetSubmission": AssetSubmission,
        "SubmitResponse": SubmitResponse,
        "Answers": idempotency.Answers,
        "Windows": rate.Windows,
        "Events": events.Events,
        "BudgetPass": budget.BudgetPass,
        "HeldStats": budget.HeldStats,
        "Placement": budget.Placement,
    }[where]


@pytest.mark.parametrize(("where", "name", "victim", "phase"), FAULTS, ids=[f"{w}.{n}" for w, n, _, _ in FAULTS])
def test_a_submission_that_fails_anywhere_in_its_write_changes_nothing(
    service, monkeypatch, where, name, victim, phase
):
    """A failure injected at one step of one submission in a batch: that submission gets an error
    and leaves no trace (no asset, event, idempotency answer, version, rate count, held statistics
    or cached library changed); every other submission of the batch is decided and committed as
    if the failing one had never come. A failure while deciding fails that submission alone; one
    while writing rolls the batch back and retries each submission alone."""
    from assetbridge.server import storage
    from assetbridge.server.service.submissions import BatchBroken, Submissions

    items = _mixed_submissions()
    _library(service, "reference")
    _library(service, "faulty")
    expected = []
    for i, (body, key, actor) in enumerate(items):
        if i == victim:
            continue
        try:
            expected.append(service.submit("reference", AssetSubmission.model_validate(body), key, actor))
        except (ServiceError, SpecMismatch) as exc:
            expected.append(exc)
    service.cached_library("faulty")  # warm: the batch's changes are carried into it
    tickets = []
    for body, key, actor in items:
        submission = AssetSubmission.model_validate(body)
        tickets.append(Ticket(Submission(submission, key, submission_hash(submission) if key else "", actor)))
    doomed = tickets[victim].payload
    current: list[object] = [None]
    fired = []
    decide, write = Submissions._decide, Submissions._write

    def tracking_decide(self, batch, item):
        current[0] = (item, _DECIDE)
        try:
            return decide(self, batch, item)
        finally:
            current[0] = None

    def tracking_write(batch, item, decision):
        current[0] = (item, _WRITE)
        try:
            return write(batch, item, decision)
        finally:
            current[0] = None

    target = _fault_target(where)
    real = getattr(target, name)

    def failing(*args, **kwargs):
        if current[0] is not None and current[0][0] is doomed and current[0][1] == phase:  # by identity
            fired.append(name)
            raise Injected(f"{where}.{name}")
        return real(*args, **kwargs)

    monkeypatch.setattr(Submissions, "_decide", tracking_decide)
    monkeypatch.setattr(Submissions, "_write", staticmethod(tracking_write))
    monkeypatch.setattr(target, name, failing)  # a module's function, or a class's (then `self` comes first in args)
    service._commit_submissions("faulty", tickets)
    monkeypatch.undo()
    assert fired, f"{where}.{name} was never called for submission {victim}"
    outcomes = []
    for ticket in tickets:
        try:
            outcomes.append(ticket.outcome())
        except Exception as exc:  # noqa: BLE001
            outcomes.append(exc)
    failed = outcomes.pop(victim)
    if phase == _DECIDE:
        assert isinstance(failed, Injected), failed
    else:
        assert isinstance(failed, BatchBroken) and isinstance(failed.__cause__, Injected), failed
    assert [_described(o, "faulty") for o in outcomes] == [_described(o, "reference") for o in expected]
    assert _state(service, "faulty") == _state(service, "reference")
    with service.db.read() as session:  # the cached library was carried forward exactly
        stored = storage.load_library(session, storage.get_library(session, "faulty"))
    cached = service.cached_library("faulty")
    assert [(a.id, a.count) for a in cached.assets] == [(a.id, a.count) for a in stored.assets]
    assert all(np.array_equal(a.stats, b.stats) for a, b in zip(cached.assets, stored.assets, strict=True))
    # and the statistics held for the next batch are those stored: one more submission decides alike
    later = AssetSubmission.model_validate(asset_body(np.random.default_rng(11)))
    assert (
        _described(service.submit("faulty", later, None, ADMIN), "faulty")[1:]
        == _described(service.submit("reference", later, None, ADMIN), "reference")[1:]
    )
    assert _state(service, "faulty") == _state(service, "reference")


@pytest.mark.parametrize("batch", [1, 4])
def test_a_connection_lost_while_deciding_fails_the_batch_with_the_databases_own_error(batch, tmp_path, request):
    """PostgreSQL ends the writer's connection while one submission is being decided (the merge's
    read of the asset it merges into; the same race as `pg_ctl stop -m immediate` under load). The
    transaction is dead for the whole batch: a lone submission gets the database's OperationalError,
    which the API answers 503, not a PendingRollbackError, which it would answer 500; in a batch,
    each submission is tried again alone and lands. Nothing half-written stays."""
    import sqlalchemy
    from sqlalchemy.exc import OperationalError

    from tests.support.stores import make_database_url

    url = make_database_url("postgresql", tmp_path, request)
    db = open_database(Settings(database_url=url))
    ensure_schema(db.write_engine, url)
    killer = sqlalchemy.create_engine(request.getfixturevalue("postgres_url"))
    try:
        service = LibraryService(db)
        service.create_library(LibraryCreate(name="lib", feature_space="test@1", dim=8, prompt_len=2, k_max=2), ADMIN)
        rng = np.random.default_rng(21)
        for _ in range(2):  # full: every later submission merges, reading the asset it merges into
            service.submit("lib", AssetSubmission.model_validate(asset_body(rng)), None, ADMIN)
        killed: list[int] = []

        def kill_once(conn, cursor, statement, parameters, context, executemany):
            if not killed and statement.lstrip().startswith("SELECT") and "WHERE assets.id =" in statement:
                killed.append(cursor.connection.info.backend_pid)
                with killer.begin() as admin:
                    admin.execute(sqlalchemy.text("select pg_terminate_backend(:pid)"), {"pid": killed[0]})

        bodies = [AssetSubmission.model_validate(asset_body(rng)) for _ in range(batch)]
        tickets = [Ticket(Submission(body, None, "", ADMIN)) for body in bodies]
        sqlalchemy.event.listen(db.write_engine, "before_cursor_execute", kill_once)
        try:
            service._commit_submissions("lib", tickets)
        finally:
            sqlalchemy.event.remove(db.write_engine, "before_cursor_execute", kill_once)
        assert killed, "no submission read an asset by id: the fault never fired"
        outcomes = []
        for ticket in tickets:
            try:
                outcomes.append(ticket.outcome()[1])
            except Exception as exc:  # noqa: BLE001
                outcomes.append(exc)
        library = service.get_library("lib")
        if batch == 1:
            (lost,) = outcomes
            assert isinstance(lost, OperationalError) and lost.connection_invalidated, repr(lost)
            assert library.submissions == 2  # nothing of it was written
        else:
            assert outcomes == ["merged"] * batch  # the broken batch, each submission again alone
            assert library.submissions == 2 + batch
        # and the pool has a live connection again: the next submission lands
        assert service.submit("lib", AssetSubmission.model_validate(asset_body(rng)), None, ADMIN)[1] == "merged"
        with db.read() as session:
            assert (
                session.scalar(sqlalchemy.text("select sum(count) from assets"))
                == service.get_library("lib").submissions
            )
    finally:
        killer.dispose()
        db.dispose()


def test_a_version_check_in_flight_across_this_workers_commit_confirms_nothing(database_url, monkeypatch):
    """A version check that read the library just before this worker committed a change to it (here
    a delete, which is not carried into the cache) must not mark the older version fresh: the next
    bridge would answer on it, with the deleted asset, for a whole freshness window."""
    from assetbridge.server import storage

    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    service = LibraryService(db, bridge_freshness=60.0)
    try:
        service.create_library(LibraryCreate(name="race", feature_space="test@1", dim=8, prompt_len=2, k_max=8), ADMIN)
        rng = np.random.default_rng(9)
        for _ in range(3):
            service.submit("race", AssetSubmission.model_validate(asset_body(rng)), None, ADMIN)
        before = service.cached_library("race")
        assert service.fresh_library("race") is before
        service.bridges.forget(["race"])  # its confirmation lapsed: the next bridge checks again
        read, go = threading.Event(), threading.Event()
        real = storage.library_version

        def stalled(engine, name):  # the real query, then a pause before the check confirms what it read
            found = real(engine, name)
            read.set()
            go.wait(10)
            return found

        monkeypatch.setattr(storage, "library_version", stalled)
        checked: list = []
        check = threading.Thread(target=lambda: checked.append(service.cached_library("race")))
        check.start()
        assert read.wait(10)
        monkeypatch.undo()
        service.delete_asset("race", before.assets[0].id, ADMIN)  # committed while the check is in flight
        go.set()
        check.join(10)
        assert checked == [before]  # that check's own caller got what it read
        assert service.fresh_library("race") is None  # but it confirmed nothing
        after = service.cached_library("race")
        assert after.version == before.version + 1 and after.size == 2
        assert service.fresh_library("race") is after
    finally:
        db.dispose()
