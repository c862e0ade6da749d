"""schema_compatibility: which servers may run against this schema (rolling upgrades)

A row per schema revision this database went through, naming the oldest code revision (a server's
head) that can still serve that schema. A server that finds the database at a revision it does
not know (a newer server ran `db upgrade`) looks its row up and runs if that oldest revision is
one of its own; so an additive ("expand") migration lets the previous version keep serving, and
only a "contract" migration, whose row names itself, turns it away. docs/deployment.md says how
to upgrade in those two steps.

This migration is itself additive: a 0.1.0 server already running keeps serving after it, though
0.1.0 refuses to start against it (that version knew no rows to read).

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

# The oldest code revision that can serve the schema this migration leaves (assetbridge.server.schema_version).
serves_from = "0005"


def upgrade() -> None:
    op.create_table(
        "schema_compatibility",
        sa.Column("revision", sa.String(32), primary_key=True),
        sa.Column("serves_from", sa.String(32), nullable=False),
    )


def downgrade() -> None:
    op.drop_table("schema_compatibility")
