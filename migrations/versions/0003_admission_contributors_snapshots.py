"""admission checks per library, who added each asset, events indexed by actor, snapshots

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("libraries", sa.Column("admission", sa.JSON, nullable=True))
    op.add_column("assets", sa.Column("contributor", sa.String(64), nullable=True))
    op.add_column("assets", sa.Column("mixed", sa.Boolean, nullable=False, server_default=sa.false()))
    op.create_index("ix_events_library_actor_created", "events", ["library", "actor", "created_at"])
    op.create_table(
        "snapshots",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("library_id", sa.Integer, sa.ForeignKey("libraries.id", ondelete="CASCADE"), nullable=False),
        sa.Column("version", sa.BigInteger, nullable=False),
        sa.Column("submissions", sa.BigInteger, nullable=False),
        sa.Column("size", sa.Integer, nullable=False),
        sa.Column("reason", sa.String(32), nullable=False),
        sa.Column("actor", sa.String(64), nullable=False),
        sa.Column("settings", sa.JSON, nullable=False),
        sa.Column("contributors", sa.JSON, nullable=False),
        sa.Column("data", sa.LargeBinary, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_snapshots_library_created", "snapshots", ["library_id", "created_at"])


def downgrade() -> None:
    op.drop_index("ix_snapshots_library_created", "snapshots")
    op.drop_table("snapshots")
    op.drop_index("ix_events_library_actor_created", "events")
    with op.batch_alter_table("assets") as batch:
        batch.drop_column("mixed")
        batch.drop_column("contributor")
    with op.batch_alter_table("libraries") as batch:
        batch.drop_column("admission")
