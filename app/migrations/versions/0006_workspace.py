"""the engineer's workspace: ink maps of runs, training predictions, activation history, indexes

- `run_ink`: the workpiece's ink map as each run started and ended (compact, zlib).
- `training_run.predictions`: predicted against measured F_h,n of each held-out trial.
- `model_activation`: who activated, deactivated or rolled back a surface's model, and when.
- indexes for the runs table's time filter and the events' run filter.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 09:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "run_ink",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("run_id", sa.Integer(), nullable=False),
        sa.Column("when", sqlmodel.sql.sqltypes.AutoString(length=8), nullable=False),
        sa.Column("t_s", sa.Float(), nullable=False),
        sa.Column("resolution_m", sa.Float(), nullable=False),
        sa.Column("n_cells", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.ForeignKeyConstraint(["run_id"], ["run.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("run_id", "when", name="uq_run_ink_run_when"),
    )
    op.create_table(
        "model_activation",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("surface_id", sa.Integer(), nullable=False),
        sa.Column("model_id", sa.Integer(), nullable=True),
        sa.Column("previous_model_id", sa.Integer(), nullable=True),
        sa.Column("action", sqlmodel.sql.sqltypes.AutoString(length=16), nullable=False),
        sa.Column("by", sqlmodel.sql.sqltypes.AutoString(length=200), nullable=False),
        sa.Column("at", sqlmodel.sql.sqltypes.UTCDateTime(), nullable=False),
        sa.ForeignKeyConstraint(["surface_id"], ["surface.id"]),
        sa.ForeignKeyConstraint(["model_id"], ["model.id"]),
        sa.ForeignKeyConstraint(["previous_model_id"], ["model.id"]),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("model_activation") as batch:
        batch.create_index("ix_model_activation_surface_id", ["surface_id"], unique=False)
        batch.create_index("ix_model_activation_at", ["at"], unique=False)
    # batch mode: SQLite cannot alter an existing table in place.
    with op.batch_alter_table("training_run") as batch:
        batch.add_column(sa.Column("predictions", sa.JSON(), nullable=True))
    with op.batch_alter_table("run") as batch:
        batch.create_index("ix_run_started_at", ["started_at"], unique=False)
    with op.batch_alter_table("safety_event") as batch:
        batch.create_index("ix_safety_event_run_id", ["run_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("safety_event") as batch:
        batch.drop_index("ix_safety_event_run_id")
    with op.batch_alter_table("run") as batch:
        batch.drop_index("ix_run_started_at")
    with op.batch_alter_table("training_run") as batch:
        batch.drop_column("predictions")
    with op.batch_alter_table("model_activation") as batch:
        batch.drop_index("ix_model_activation_at")
        batch.drop_index("ix_model_activation_surface_id")
    op.drop_table("model_activation")
    op.drop_table("run_ink")
