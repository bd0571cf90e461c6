"""one chunk per (run, seq)

The recorder numbers each run's chunks 0, 1, 2, ...; the database refuses a second chunk with the
same number, so no chunk is ever stored twice.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15 16:10:00
"""

from __future__ import annotations

from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # batch mode: SQLite cannot add a constraint to an existing table in place.
    with op.batch_alter_table("samplechunk") as batch:
        batch.create_unique_constraint("uq_samplechunk_run_seq", ["run_id", "seq"])


def downgrade() -> None:
    with op.batch_alter_table("samplechunk") as batch:
        batch.drop_constraint("uq_samplechunk_run_seq", type_="unique")
