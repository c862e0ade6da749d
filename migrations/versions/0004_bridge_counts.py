"""bridges answered per library and minute (the console's activity view)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "bridge_counts",
        sa.Column("library", sa.String(64), primary_key=True),
        sa.Column("minute", sa.DateTime(timezone=True), primary_key=True),
        sa.Column("bridges", sa.BigInteger, nullable=False),
    )


def downgrade() -> None:
    op.drop_table("bridge_counts")
