"""events and idempotency_keys take 64-bit ids on PostgreSQL

Both get a row per submission (an event each, an Idempotency-Key's answer each), so a busy fleet
could use up the 2^31 - 1 ids of PostgreSQL's integer (its sequence stops there too). SQLite's
INTEGER PRIMARY KEY is 64-bit already; nothing changes there.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None

TABLES = ("events", "idempotency_keys")


def upgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    for table in TABLES:
        op.alter_column(table, "id", type_=sa.BigInteger, existing_type=sa.Integer, existing_nullable=False)
        # the id's sequence was made AS integer (a serial column): widen it too, or it still stops at 2^31 - 1
        op.execute(f"ALTER SEQUENCE {_sequence(table)} AS bigint MAXVALUE 9223372036854775807")


def downgrade() -> None:
    if op.get_bind().dialect.name != "postgresql":
        return
    for table in TABLES:
        op.execute(f"ALTER SEQUENCE {_sequence(table)} AS integer MAXVALUE 2147483647")
        op.alter_column(table, "id", type_=sa.Integer, existing_type=sa.BigInteger, existing_nullable=False)


def _sequence(table: str) -> str:
    name = op.get_bind().execute(sa.text("SELECT pg_get_serial_sequence(:table, 'id')"), {"table": table}).scalar()
    if name is None:
        raise RuntimeError(f"{table}.id has no sequence; this database was not made by assetbridge's migrations")
    return str(name)
