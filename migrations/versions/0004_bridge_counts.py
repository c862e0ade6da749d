"""bridges answered per library and minute (the console's activity view); events name their asset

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
    op.add_column("events", sa.Column("asset_id", sa.String(64), nullable=True))
    # the asset an existing event names, from its JSON detail
    if op.get_bind().dialect.name == "postgresql":
        op.execute("UPDATE events SET asset_id = detail::json->>'asset_id'")
    else:
        op.execute("UPDATE events SET asset_id = json_extract(detail, '$.asset_id')")
    op.create_index("ix_events_library_asset", "events", ["library", "asset_id"])


def downgrade() -> None:
    op.drop_index("ix_events_library_asset", "events")
    with op.batch_alter_table("events") as batch:
        batch.drop_column("asset_id")
    op.drop_table("bridge_counts")
