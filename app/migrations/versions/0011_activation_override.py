"""model activations: the reason an engineer gave for activating a model that beats neither baseline

A model whose cross-validated force RMSE is above both baselines' on a surface is refused there
unless an engineer overrides with a written reason; the reason is kept with the activation.

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-25 03:20:00
"""

from __future__ import annotations

import sqlalchemy as sa
import sqlmodel
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # batch mode: SQLite cannot alter an existing table in place.
    with op.batch_alter_table("model_activation") as batch:
        reason = sqlmodel.sql.sqltypes.AutoString(length=300)
        batch.add_column(sa.Column("override_reason", reason, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("model_activation") as batch:
        batch.drop_column("override_reason")
