"""Asset submissions: admission checks, the rate limit, idempotency and the budget, group-committed.

Concurrent submissions to one library are applied together, in one transaction under the
library's lock (server/group_commit.py queues them): each is decided as if it came alone, in the
order they queued (tests/server/test_parity.py), and answered only after the commit that holds it.

**Each submission commits whole or not at all.** Its step has two phases: `_decide` reads and
computes everything the submission will write (its answer included) and changes nothing, so an
error raised there, of any kind, leaves the batch as it was and becomes that submission's answer;
`_write` then only assigns what was decided. Should `_write` fail all the same, the whole
transaction rolls back and every submission of the batch is tried again alone
(tests/server/test_group_commit.py injects a failure at every step of both phases).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.exc import SQLAlchemyError

from assetbridge.core import Asset, new_asset_id, stats_w2
from assetbridge.schemas import AssetSubmission, SubmitResponse

from ..auth import Principal
from ..errors import Unprocessable
from ..group_commit import GroupCommit, Ticket
from ..models import LibraryRow, utcnow
from .base import Context
from .bridges import Bridges
from .budget import BudgetPass, HeldLibraries, Placement
from .events import Events
from .idempotency import Answers, submission_hash
from .rate import RateLimiter, Windows
from .views import asset_meta

Outcome = tuple[dict[str, Any], str | None]  # (the answer's JSON, "added" | "merged" | None for a replay)


@dataclass
class Submission:
    """One asset submission waiting for its library's next group commit."""

    body: AssetSubmission
    idempotency_key: str | None
    request_hash: str
    actor: Principal


def admission_refusal(row: LibraryRow, body: AssetSubmission) -> tuple[str, str] | None:
    """(check, message) for the first admission check the submission fails, None if it passes."""
    checks = row.admission or {}
    bound = checks.get("max_prompt_norm")
    if bound is not None:
        norm = float(np.linalg.norm(body.prompt.array))
        if not norm <= bound:
            return "max_prompt_norm", f"the prompt's norm {norm:.4g} is above this library's bound {bound:.4g}"
    bound = checks.get("max_source_w2")
    if bound is not None:
        source = row.source_matrix()
        if source is None:
            return (
                "max_source_w2",
                "this library checks W2 to its source statistics but has none; an admin must PUT them",
            )
        w2 = float(stats_w2(body.stats(), source[-1]))
        if not w2 <= bound:
            return (
                "max_source_w2",
                f"the statistics lie {w2:.4g} (W2) from the source's, beyond this library's radius {bound:.4g}",
            )
    lo, hi = checks.get("min_uncertainty"), checks.get("max_uncertainty")
    u = float(body.uncertainty)
    if lo is not None and not u >= lo:
        return "min_uncertainty", f"uncertainty {u:.4g} is below this library's minimum {lo:.4g}"
    if hi is not None and not u <= hi:
        return "max_uncertainty", f"uncertainty {u:.4g} is above this library's maximum {hi:.4g}"
    return None


@dataclass(frozen=True)
class Decision:
    """What one submission will write, decided before anything is written."""

    answer: Outcome | Exception
    now: datetime | None = None  # None: a replay, which counts nowhere
    event: dict[str, Any] | None = None  # a refusal's event (an admitted step carries its own)
    step: Placement | None = None
    version: int = 0
    carried: Asset | None = None  # the asset as stored, for the bridge cache


@dataclass
class _Batch:
    """One group commit's state while it applies its submissions in order."""

    row: LibraryRow
    budget: BudgetPass
    answers: Answers
    windows: Windows
    changes: list[tuple[int | None, Asset]]  # (None: added | merged into k, the asset), for the bridge cache


class Submissions:
    def __init__(self, ctx: Context, rate: RateLimiter, bridges: Bridges) -> None:
        self.ctx, self.rate, self.bridges = ctx, rate, bridges
        self.held = HeldLibraries()
        self.commits = GroupCommit(self.commit)

    def submit(self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal) -> Outcome:
        """One submission in its own transaction (the HTTP route goes through submit_async)."""
        ticket = Ticket(self.prepare(name, body, idempotency_key, actor))
        self.commit(name, [ticket])
        result: Outcome = ticket.outcome()
        return result

    async def submit_async(
        self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal
    ) -> Outcome:
        """submit, group-committed with the submissions to the same library queued meanwhile."""
        result: Outcome = await self.commits.submit(name, self.prepare(name, body, idempotency_key, actor))
        return result

    def prepare(self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal) -> Submission:
        self.rate.gate(name, actor)  # a key this process already refused: 429 before it queues
        return Submission(body, idempotency_key, submission_hash(body) if idempotency_key else "", actor)

    def commit(self, name: str, tickets: list[Ticket]) -> None:
        """Apply queued submissions to one library in one transaction, then settle their tickets.
        If the transaction fails as a whole, each submission is tried again alone, so one that
        breaks it cannot take the others down with it."""
        try:
            outcomes = self._apply(name, [ticket.payload for ticket in tickets])
        except Exception as exc:
            if len(tickets) == 1:
                tickets[0].fail(exc)
                return
            for ticket in tickets:
                self.commit(name, [ticket])
            return
        for ticket, outcome in zip(tickets, outcomes, strict=True):
            if isinstance(outcome, Exception):
                ticket.fail(outcome)
            else:
                ticket.resolve(outcome)

    def _apply(self, name: str, items: list[Submission]) -> list[Outcome | Exception]:
        """Each submission's answer, or the error it gets; all written by one commit: the statistics
        from memory (HeldLibraries) or one read, the idempotency keys from one query, the rate
        windows from one query per key, and the new assets and events in one INSERT each."""
        with self.ctx.locked(name) as (session, row):
            before = row.version
            budget = BudgetPass(session, row, self.held.take(session, row), Events(name))
            keys = [item.idempotency_key for item in items if item.idempotency_key]
            batch = _Batch(
                row, budget, Answers(session, row, self.ctx.settings.idempotency_ttl, keys),
                self.rate.windows(session, row), [],
            )  # fmt: skip
            outcomes = [self._step(batch, item) for item in items]
            budget.write()
            budget.held.key = (row.created_at, row.version)
            library_id, after = row.id, row.version
        self.held.keep(library_id, budget.held)  # only after the commit: a rolled-back batch leaves nothing held
        self.bridges.carry(library_id, before, after, batch.changes)
        return outcomes

    def _step(self, batch: _Batch, item: Submission) -> Outcome | Exception:
        try:
            decision = self._decide(batch, item)
        except SQLAlchemyError:
            # The database failed under this submission (a lost connection, a deadlock): the session's
            # transaction is dead for every submission of the batch, so the batch fails, and is retried
            # one by one. Kept as this submission's answer, it would commit nothing and come back as a
            # PendingRollbackError (a 500) instead of the database's own error (a 503).
            raise
        except Exception as exc:  # noqa: BLE001 - a refusal (ServiceError, SpecMismatch) or a failure: nothing written
            return exc
        try:
            self._write(batch, item, decision)
        except SQLAlchemyError:
            raise  # the database's own error, as above: the batch rolls back with it
        except Exception as exc:  # a half-written submission: the whole batch rolls back
            raise BatchBroken(f"a submission failed half-way through its write: {exc!r}") from exc
        return decision.answer

    def _decide(self, batch: _Batch, item: Submission) -> Decision:
        """Everything this submission will write, and its answer; changes nothing."""
        body, actor, key, row = item.body, item.actor, item.idempotency_key, batch.row
        body.check_spec(batch.budget.spec)
        replay = batch.answers.replay(key, item.request_hash)
        if replay is not None:
            return Decision((replay, None))
        now = utcnow()
        batch.windows.check(actor, now)
        refusal = admission_refusal(row, body)
        if refusal is not None:  # it writes the record of the refusal only, committed before the 422
            detail = {"check": refusal[0], "agent_id": body.agent_id}
            event = batch.budget.events.row("asset_refused", actor.key_id, detail, now)
            return Decision(Unprocessable(refusal[1], ("body",), f"admission.{refusal[0]}"), now, event)
        incoming = Asset(
            id=new_asset_id(),  # 122 random bits; a clash would fail the batch, whose retry draws new ids
            prompt=body.prompt.array,
            stats=body.stats(),
            uncertainty=float(body.uncertainty),
            count=1,
            agent_id=body.agent_id,
        )
        step = batch.budget.plan(incoming, actor.key_id, now)
        version, event = batch.budget.submitted(step, actor.key_id)
        out = asset_meta(step.row.id, step.count, step.uncertainty, step.row.agent_id, step.row.created_at, now)
        response = SubmitResponse(action=step.action, asset=out, library_version=version).model_dump(mode="json")
        return Decision((response, step.action), now, event, step, version, step.asset())

    @staticmethod
    def _write(batch: _Batch, item: Submission, decision: Decision) -> None:
        """Write what _decide decided: assignments only."""
        if decision.now is None:  # a replay
            return
        step, event = decision.step, decision.event
        if step is not None and event is not None and decision.carried is not None:
            batch.budget.apply_submitted(step, 1, decision.version, event)
            batch.changes.append((step.k, decision.carried))
            assert not isinstance(decision.answer, Exception)
            batch.answers.remember(item.idempotency_key, item.request_hash, decision.answer[0])
        elif event is not None:
            batch.budget.events.rows.append(event)
        batch.windows.count(item.actor, decision.now)  # this key's later submissions in the batch see this one


class BatchBroken(RuntimeError):
    """A submission failed after it began to write: its batch is rolled back and retried one by one."""
