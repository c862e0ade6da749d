"""Libraries on the wire: creation, settings changes, what a library shows."""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, Optional, TypeVar, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    GetCoreSchemaHandler,
    GetJsonSchemaHandler,
    StringConstraints,
    field_validator,
    model_validator,
)
from pydantic_core import core_schema

from assetbridge.core import LibrarySpec, MergeRule

from . import examples

# A name is a URL path segment and a download's file name: it starts with a letter or digit,
# so ".", "..", ".hidden" and "-flag" are refused along with slashes, quotes and spaces.
LIBRARY_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
LibraryName = Annotated[
    str,
    StringConstraints(pattern=LIBRARY_NAME_PATTERN, min_length=1, max_length=64),
    Field(examples=[examples.EXAMPLE_LIBRARY]),
]
# A body field that names a library. The server checks the caller's scope on every one of them
# (server/auth.py libraries_named), so a new field of this type is authorised without a new line.
NAMES_LIBRARY = "x-names-library"
LibraryRef = Annotated[LibraryName, Field(json_schema_extra={NAMES_LIBRARY: True})]
# Free text a client names things with (a feature space, an agent id) may hold any printable character.
# Control characters (Unicode's Cc: U+0000-U+001F and U+007F-U+009F) are refused: NUL because PostgreSQL's
# text and jsonb cannot store it (one would fail there and pass on SQLite), the others because these names
# are printed on operators' terminals and in logs, where an escape sequence or a line break in a name
# could rewrite what an operator sees (a colour, a cleared screen, a forged line). So are the
# bidirectional formatting characters (Unicode's Bidi_Control: U+061C, U+200E, U+200F, U+202A-U+202E,
# U+2066-U+2069): invisible, they reorder the text around them as a terminal or the console shows it,
# so an agent id "<U+202E>1-tobor" shows as "robot-1" (the "Trojan Source" trick, played on names).
NUL = "\x00"
_CONTROL_NAMES = {
    0x00: "NUL",
    0x09: "tab",
    0x0A: "line feed",
    0x0D: "carriage return",
    0x1B: "escape",
    0x061C: "Arabic letter mark",
    0x200E: "left-to-right mark",
    0x200F: "right-to-left mark",
    0x202A: "left-to-right embedding",
    0x202B: "right-to-left embedding",
    0x202C: "pop directional formatting",
    0x202D: "left-to-right override",
    0x202E: "right-to-left override",
    0x2066: "left-to-right isolate",
    0x2067: "right-to-left isolate",
    0x2068: "first strong isolate",
    0x2069: "pop directional isolate",
}
# Unicode's Bidi_Control and Cc, as a regular expression's character ranges (Python's re and ECMA-262 alike;
# the console escapes the first set with the same ranges, server/console/ui.js, and a test holds them equal)
BIDI_RANGES = r"\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069"
_CONTROL_RANGES = r"\x00-\x1f\x7f-\x9f" + BIDI_RANGES
CONTROL = re.compile(f"[{_CONTROL_RANGES}]")  # one control or bidirectional formatting character


def first_control(text: str) -> str | None:
    """A description of text's first control or bidirectional formatting character ("U+001B (escape) at
    position 5"), or None."""
    found = CONTROL.search(text)
    if found is None:
        return None
    code, name = ord(found.group()), _CONTROL_NAMES.get(ord(found.group()))
    return f"U+{code:04X}{f' ({name})' if name else ''} at position {found.start()}"


def without_control(text: str) -> str:
    found = first_control(text)
    if found is not None:
        raise ValueError(f"must not contain control or bidirectional formatting characters: {found}")
    return text


class _NoControl:
    """Annotated metadata for text with no control or bidirectional formatting character: without_control checks it (its message names
    the character and where it is), and the OpenAPI document states it as a pattern for clients. Placed
    after a StringConstraints, whose length messages come first."""

    PATTERN = f"^[^{_CONTROL_RANGES}]*$"

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(without_control, handler(source))

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> dict[str, Any]:
        return {**handler(schema), "pattern": self.PATTERN}


NoControl = _NoControl()
FeatureSpace = Annotated[str, StringConstraints(min_length=1, max_length=256), NoControl]


# Asset and key ids: the server makes them (hex); imported files must use the same alphabet.
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"

# Bounds keep a single request from asking for absurd allocations; they are far
# above any policy in use (DUET/HAMT: C = 768, L = 4, K_max = 32).
MAX_DIM = 16384
MAX_PROMPT_LEN = 1024
MAX_K = 4096

KMax = Annotated[int, Field(ge=1, le=MAX_K, description="capacity budget K_max")]
Lam = Annotated[float, Field(ge=0, le=1e6, allow_inf_nan=False, description="uncertainty regulariser lambda")]
Tau = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False, description="coverage ratio: covered if d_p < tau * d_0")]


class Strict(BaseModel):
    """Unknown fields are refused: a typo must not be silently ignored. Requests only: what the server
    answers is read leniently (docs/compatibility.md)."""

    model_config = ConfigDict(extra="forbid")


def strict_with_example(example: dict[str, Any]) -> ConfigDict:
    """A Strict model's config with one example request (schemas/examples.py) in the OpenAPI document."""
    return ConfigDict(extra="forbid", json_schema_extra={"examples": [example]})


# An enumerated value in an answer: one this version knows, or any other string a newer server
# sends, kept as it came (docs/compatibility.md). Requests keep the closed Literal.
Known = TypeVar("Known")
Open = Union[Known, str]  # noqa: UP007 - evaluated at import, and the client runs on Python 3.9


# Optional, not `float | None`: evaluated at import, and the client runs on Python 3.9.
Bound = Annotated[Optional[float], Field(gt=0, le=1e12, allow_inf_nan=False)]  # noqa: UP045


class Admission(Strict):
    """What one key may add to this library. Every check is off when null; a refused asset is a
    422 naming the check, recorded in the library's events."""

    submit_rate_per_minute: Annotated[int | None, Field(ge=1, le=1_000_000)] = Field(
        None,
        description="submissions per agent key per minute (refused ones count); null: the server's default "
        "(ASSETBRIDGE_SUBMIT_RATE_PER_MINUTE). Admin keys are not limited",
    )
    max_prompt_norm: Bound = Field(None, description="largest Frobenius norm of a submitted prompt")
    max_source_w2: Bound = Field(
        None, description="largest W2 distance of a submitted asset's statistics from the library's source statistics"
    )
    min_uncertainty: Annotated[float | None, Field(ge=0, le=1e12, allow_inf_nan=False)] = None
    max_uncertainty: Annotated[float | None, Field(ge=0, le=1e12, allow_inf_nan=False)] = None

    @model_validator(mode="after")
    def _ordered(self) -> Admission:
        lo, hi = self.min_uncertainty, self.max_uncertainty
        if lo is not None and hi is not None and lo > hi:
            raise ValueError("min_uncertainty is above max_uncertainty")
        return self


class LibraryCreate(Strict):
    model_config = strict_with_example(examples.LIBRARY_CREATE)

    name: LibraryRef
    feature_space: FeatureSpace = Field(
        description="model name + checkpoint hash; assets of another feature space are refused"
    )
    dim: Annotated[int, Field(ge=1, le=MAX_DIM, description="feature width C")]
    prompt_len: Annotated[int, Field(ge=1, le=MAX_PROMPT_LEN, description="prompt length L")]
    k_max: KMax = 32
    lam: Lam = 0.4
    tau: Tau = 0.7
    merge_rule: MergeRule = "paper"
    admission: Admission = Field(default_factory=Admission)

    def to_spec(self) -> LibrarySpec:
        return LibrarySpec.from_mapping(self)


def _present_and_not_null(schema: dict[str, Any]) -> None:
    """The PATCH body's schema as the server checks it: at least one field, none of them null (the
    model's None only means "not given"), so generated clients and fuzzers send what is accepted."""
    schema["minProperties"] = 1
    schema["examples"] = [examples.LIBRARY_UPDATE]
    for field in schema.get("properties", {}).values():
        choices = field.pop("anyOf", None)
        if choices is not None:
            field.update(next(c for c in choices if c.get("type") != "null"))
        field.pop("default", None)


class LibraryUpdate(Strict):
    """PATCH body: any of the mutable settings. Lowering k_max merges nearest pairs; admission
    replaces the whole set of checks (give every check you want on)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=_present_and_not_null)

    k_max: KMax | None = None
    lam: Lam | None = None
    tau: Tau | None = None
    merge_rule: MergeRule | None = None
    admission: Admission | None = None

    @model_validator(mode="after")
    def _something_to_change(self) -> LibraryUpdate:
        if not self.model_fields_set:
            raise ValueError("give at least one of k_max, lam, tau, merge_rule, admission")
        for name in self.model_fields_set:
            if getattr(self, name) is None:
                raise ValueError(f"{name} may not be null")
        return self


class AdmissionOut(Admission):
    """A library's admission checks as the server shows them; a check this version does not know
    (a newer server's) is kept, so changing one setting and sending the set back keeps it too."""

    model_config = ConfigDict(extra="allow")


class LibraryOut(BaseModel):
    name: str
    feature_space: str
    dim: int
    prompt_len: int
    k_max: int
    lam: float
    tau: float
    merge_rule: Open[MergeRule]
    admission: AdmissionOut
    size: int
    version: int
    submissions: int
    created_at: datetime
    updated_at: datetime

    @field_validator("admission", mode="before")
    @classmethod
    def _from_settings(cls, value: Any) -> Any:
        """The server builds it from a library's Admission: read that as the checks it holds."""
        return value.model_dump() if isinstance(value, Admission) and not isinstance(value, AdmissionOut) else value

    def to_spec(self) -> LibrarySpec:
        return LibrarySpec.from_mapping(self)


class Contributions(BaseModel):
    """What one key contributed to one library (from the assets and the events)."""

    library: str
    key_id: str
    submissions: int = Field(description="submissions it made that were accepted")
    refused: int = Field(description="submissions refused by an admission check")
    own: list[str] = Field(description="assets it added that hold nothing else: DELETE .../contributions removes them")
    mixed: list[str] = Field(
        description="assets it added or merged into that now mix other contributions; they stay (delete one by id)"
    )
    merges: int = Field(description="library merges it ran")
    imports: int = Field(description="files it imported")


class ContributionsRemoved(Contributions):
    removed: int = Field(description="assets deleted by this call")


SnapshotReason = Literal["manual", "before_merge", "before_import", "before_k_max", "before_restore"]


class SnapshotOut(BaseModel):
    """A point-in-time copy of a library (its assets, source statistics and settings)."""

    id: str
    library: str
    version: int = Field(description="the library's version when the snapshot was taken")
    size: int
    submissions: int
    reason: Open[SnapshotReason] = Field(
        description="manual, or the change it was taken before (kept under a retention); a newer server may add reasons"
    )
    actor: str
    created_at: datetime


# On a field of library names: each must be a library that shares the path library's feature space, dim and
# prompt_len, and is not that library (JSON Schema cannot compare a value with another resource's fields).
SAME_SPEC = "x-assetbridge-same-spec-as-path"


class MergeRequest(Strict):
    model_config = strict_with_example(examples.MERGE)

    sources: Annotated[list[LibraryRef], Field(min_length=1, max_length=64)] = Field(
        description="libraries of the same feature space, dim and prompt_len as this one, not this one itself",
        json_schema_extra={SAME_SPEC: True},
    )


class MergeResult(BaseModel):
    added: int
    merged: int
    library_version: int


ImportResult = MergeResult

Item = TypeVar("Item")


class Page(BaseModel, Generic[Item]):
    """A page of a list; pass next_cursor back as ?cursor= for the next one (null: the end)."""

    items: list[Item]
    next_cursor: str | None = None


EventKind = Literal[
    "library_created",
    "library_updated",
    "library_deleted",
    "source_stats_set",
    "asset_added",
    "asset_merged",
    "asset_deleted",
    "imported",
    "merged_from",
    "asset_refused",
    "contributions_removed",
    "snapshot_taken",
    "snapshot_deleted",
    "restored",
]


class EventOut(BaseModel):
    id: int
    library: str
    kind: Open[EventKind] = Field(description="one of EventKind; a newer server may add kinds")
    actor: str
    detail: dict[str, Any]
    created_at: datetime


class LibraryPage(Page[LibraryOut]):
    """A page of libraries (GET /v1/libraries)."""


class EventPage(Page[EventOut]):
    """A page of a library's audit trail (GET /v1/libraries/{name}/events)."""
