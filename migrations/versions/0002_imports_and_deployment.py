"""imports recorded per library (checksum, origin), and the deployment's stable id

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "imports",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("library_id", sa.Integer, sa.ForeignKey("libraries.id", ondelete="CASCADE"), nullable=False),
        sa.Column("checksum", sa.String(64), nullable=False),
        sa.Column("deployment", sa.String(64), nullable=True),
        sa.Column("exported_library", sa.String(64), nullable=True),
        sa.Column("exported_version", sa.BigInteger, nullable=True),
        sa.Column("actor", sa.String(64), nullable=False),
        sa.Column("created_at", TS, nullable=False),
    )
    op.create_index("ix_imports_library_checksum", "imports", ["library_id", "checksum"])
    op.create_table(
        "deployment",
        sa.Column("slot", sa.Integer, primary_key=True),
        sa.Column("id", sa.String(64), nullable=False, unique=True),
        sa.Column("created_at", TS, nullable=False),
    )


def downgrade() -> None:
    op.drop_table("deployment")
    op.drop_index("ix_imports_library_checksum", "imports")
    op.drop_table("imports")
