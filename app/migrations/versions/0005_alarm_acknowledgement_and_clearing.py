"""alarms: acknowledgement and clearing of safety events

Each safety event is an alarm. An operator acknowledges it (when, by whom); the reset that ends
its trip clears it (when, by whom: every alarm one reset cleared has the same time). An alarm is
active until cleared.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15 17:20:00
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # batch mode: SQLite cannot alter an existing table in place.
    with op.batch_alter_table("safety_event") as batch:
        batch.add_column(
            sa.Column("acknowledged_at", sqlmodel.sql.sqltypes.UTCDateTime(), nullable=True)
        )
        batch.add_column(
            sa.Column(
                "acknowledged_by", sqlmodel.sql.sqltypes.AutoString(length=100), nullable=True
            )
        )
        batch.add_column(
            sa.Column("cleared_at", sqlmodel.sql.sqltypes.UTCDateTime(), nullable=True)
        )
        batch.add_column(
            sa.Column("cleared_by", sqlmodel.sql.sqltypes.AutoString(length=100), nullable=True)
        )
        batch.create_index("ix_safety_event_cleared_at", ["cleared_at"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("safety_event") as batch:
        batch.drop_index("ix_safety_event_cleared_at")
        batch.drop_column("cleared_by")
        batch.drop_column("cleared_at")
        batch.drop_column("acknowledged_by")
        batch.drop_column("acknowledged_at")
