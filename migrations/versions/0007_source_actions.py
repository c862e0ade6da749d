"""source_actions: a library's source action prior (the prior test's reference), beside its source statistics

The frozen policy's mean action distribution on clean source steps, little-endian float64 (A,), null
where none was put. A fresh agent with the prior test (AgentConfig(accept="prior")) reads it from the
library as it reads the source statistics, so it needs no source data of its own.

Additive: servers at 0005 and 0006 keep serving (they neither read nor write the column).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None

# The oldest code revision that can serve the schema this migration leaves (assetbridge.server.schema_version).
serves_from = "0005"


def upgrade() -> None:
    op.add_column("libraries", sa.Column("source_actions", sa.LargeBinary, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("libraries") as batch:
        batch.drop_column("source_actions")
