"""alarms: shelving, with a reason and a time limit

A shelved alarm is kept and listed, and not announced until its shelf time runs out (ISA-18.2:
shelving is temporary and its reason is recorded).

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-21 22:30:00
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # batch mode: SQLite cannot alter an existing table in place.
    with op.batch_alter_table("safety_event") as batch:
        batch.add_column(
            sa.Column("shelved_until", sqlmodel.sql.sqltypes.UTCDateTime(), nullable=True)
        )
        batch.add_column(
            sa.Column("shelved_by", sqlmodel.sql.sqltypes.AutoString(length=100), nullable=True)
        )
        batch.add_column(
            sa.Column("shelved_reason", sqlmodel.sql.sqltypes.AutoString(length=300), nullable=True)
        )


def downgrade() -> None:
    with op.batch_alter_table("safety_event") as batch:
        batch.drop_column("shelved_reason")
        batch.drop_column("shelved_by")
        batch.drop_column("shelved_until")
