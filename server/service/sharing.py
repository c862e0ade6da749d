"""Moving assets between libraries and deployments: export, import (exactly once), merge.

An import or a merge absorbs the incoming assets heaviest first, each carrying its submissions,
through the same budget pass as a submission (service/budget.py), after an automatic snapshot.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from assetbridge.core import Asset, heaviest_first
from assetbridge.schemas import MergeResult
from assetbridge.schemas.library_file import LibraryFile, LibraryFileError

from .. import storage
from ..auth import Principal
from ..errors import Conflict, Unprocessable
from ..models import ImportRow, LibraryRow, utcnow
from .base import Context
from .budget import BudgetPass, HeldStats
from .events import Events
from .idempotency import Answers, request_hash
from .snapshots import Snapshots


def _text(value: object) -> str | None:
    return None if value is None else str(value)[:64]


def _integer(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


@dataclass(frozen=True)
class Upload:
    """A library file posted for import, parsed (Sharing.read)."""

    file: LibraryFile
    checksum: str  # sha256 of its bytes
    deployment: str | None  # the deployment it says it was exported from
    library: str | None  # ... and the library
    version: int | None  # ... and that library's version
    copies_from: str | None  # the library of this deployment it is an export of: the import copies it

    @property
    def source(self) -> tuple[str, str, int] | None:
        """(deployment, library, version) when the file names all three: two exports of one version
        are the same assets under different export times, so they are one import."""
        if self.deployment and self.library and self.version is not None:
            return self.deployment, self.library, self.version
        return None


class Sharing:
    def __init__(self, ctx: Context, snapshots: Snapshots) -> None:
        self.ctx, self.snapshots = ctx, snapshots

    def export(self, name: str) -> bytes:
        with self.ctx.reading(name) as (session, row):
            library = storage.load_library(session, row)
            version, submissions = row.version, row.submissions
        provenance = {
            "library": name,
            "version": version,
            "submissions": submissions,
            "exported_at": utcnow().isoformat(),
            "deployment": self.ctx.deployment_id(),
        }
        return LibraryFile.from_library(library, provenance).encode()

    def read(self, data: bytes) -> Upload:
        """Parse a posted library file (422 if it is not one)."""
        try:
            incoming = LibraryFile.decode(data)
        except LibraryFileError as exc:
            raise Unprocessable(str(exc), ("body",), "library_file") from None
        origin = incoming.provenance or {}
        deployment, library = _text(origin.get("deployment")), _text(origin.get("library"))
        ours = library if library and deployment == self.ctx.deployment_id() else None
        return Upload(
            incoming, hashlib.sha256(data).hexdigest(), deployment, library, _integer(origin.get("version")), ours
        )

    def import_file(
        self, name: str, upload: Upload, actor: Principal, idempotency_key: str | None = None, force: bool = False
    ) -> tuple[dict[str, Any], bool]:
        """Absorb a library file once. Returns (MergeResult JSON, replayed). The same
        Idempotency-Key with the same file replays the first answer; a file (or a source version)
        this library has already imported is refused with 409 unless force. The caller has
        authorised the actor on the library the file copies (Upload.copies_from)."""
        source = upload.source
        hashed = request_hash("import", (repr(source) if source else upload.checksum).encode())
        with self.ctx.locked(name) as (session, row):
            answers = Answers.of(session, row, self.ctx.settings.idempotency_ttl, idempotency_key)
            if (replay := answers.replay(idempotency_key, hashed)) is not None:
                return replay, True
            if not force:
                _refuse_second_import(session, row, upload.checksum, source)
            try:
                upload.file.check_fits(row.spec())
            except LibraryFileError as exc:
                raise Unprocessable(str(exc), ("body",), "library_file") from None
            self.snapshots.take(session, row, actor, "before_import")
            events = Events(name)
            tally = self._absorb(session, row, upload.file.to_library().assets, actor, events)
            if upload.file.source_stats is not None and row.source_stats is None:
                stats = upload.file.source_stats.astype("<f4")
                row.source_stats, row.source_layers = stats.tobytes(), stats.shape[0]
                row.touch()
            if upload.file.source_actions is not None and row.source_actions is None:  # as the statistics
                row.source_actions = upload.file.source_actions.astype("<f8").tobytes()
                row.touch()
            session.add(
                ImportRow(
                    library_id=row.id,
                    checksum=upload.checksum,
                    deployment=upload.deployment,
                    exported_library=upload.library,
                    exported_version=upload.version,
                    actor=actor.key_id,
                    created_at=utcnow(),
                )
            )
            events.add(
                "imported",
                actor.key_id,
                provenance=upload.file.provenance,
                checksum=upload.checksum,
                deployment=upload.deployment,
                exported_version=upload.version,
                forced=bool(force),
                version=row.version,
                **tally,
            )
            events.write(session)
            response = MergeResult(library_version=row.version, **tally).model_dump(mode="json")
            answers.remember(idempotency_key, hashed, response)
            return response, False

    def merge(
        self, name: str, sources: list[str], actor: Principal, idempotency_key: str | None = None
    ) -> tuple[dict[str, Any], bool]:
        """Absorb the sources' assets. Returns (MergeResult JSON, replayed); the same Idempotency-Key
        with the same sources replays the first answer instead of merging twice."""
        unique = list(dict.fromkeys(sources))
        hashed = request_hash("merge", json.dumps(unique).encode())
        with self.ctx.locked(name) as (session, row):
            answers = Answers.of(session, row, self.ctx.settings.idempotency_ttl, idempotency_key)
            if (replay := answers.replay(idempotency_key, hashed)) is not None:
                return replay, True
            spec = row.spec()
            assets: list[Asset] = []
            for source in unique:
                if source == name:
                    raise Unprocessable("a library cannot be merged into itself", ("body", "sources"))
                other = storage.get_library(session, source)
                field = spec.mismatch(other.spec())
                if field is not None:
                    raise Unprocessable(
                        f"library {source!r} has {field} {getattr(other, field)!r}, {name!r} has {getattr(spec, field)!r}",
                        ("body", "sources"),
                    )
                assets.extend(r.to_core() for r in storage.asset_rows(session, other.id))
            self.snapshots.take(session, row, actor, "before_merge")
            events = Events(name)
            tally = self._absorb(session, row, assets, actor, events)
            events.add("merged_from", actor.key_id, sources=unique, version=row.version, **tally)
            events.write(session)
            response = MergeResult(library_version=row.version, **tally).model_dump(mode="json")
            answers.remember(idempotency_key, hashed, response)
            return response, False

    @staticmethod
    def _absorb(
        session: Session, row: LibraryRow, assets: list[Asset], actor: Principal, events: Events
    ) -> dict[str, int]:
        """The assets heaviest first (stable), each carrying its count, under row's budget: the
        decisions and events of one submission at a time, in one pass (an import of K assets
        costs O(K) row writes, not K reads of the library)."""
        budget = BudgetPass(session, row, HeldStats.read(session, row), events)
        tally = budget.absorb(heaviest_first(assets), actor.key_id)
        budget.write()
        return tally


def _refuse_second_import(
    session: Session, row: LibraryRow, checksum: str, source: tuple[str, str, int] | None
) -> None:
    """409 (its message says "already imported") for a file, or a source version, this library has
    imported before."""
    earlier = session.scalars(
        select(ImportRow).where(ImportRow.library_id == row.id, ImportRow.checksum == checksum).order_by(ImportRow.id)
    ).first()
    what = f"this file (sha256 {checksum[:16]}...)"
    if earlier is None and source is not None:
        deployment, library, version = source
        earlier = session.scalars(
            select(ImportRow)
            .where(
                ImportRow.library_id == row.id,
                ImportRow.deployment == deployment,
                ImportRow.exported_library == library,
                ImportRow.exported_version == version,
            )
            .order_by(ImportRow.id)
        ).first()
        what = f"version {version} of library {library!r} of deployment {deployment}"
    if earlier is not None:
        raise Conflict(
            f"{what} was already imported into {row.name!r} at {earlier.created_at.isoformat()} by key "
            f"{earlier.actor}; importing it again would count its assets twice. Add ?force=true to import it anyway"
        )
