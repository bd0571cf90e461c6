"""safety events: the software STOP's reason is `protective_stop`

The software STOP is a protective stop; an emergency stop is only the hard-wired one. Stored
events of the STOP said `estop`: they now say `protective_stop`, as new ones do.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-21 22:20:00
"""

from __future__ import annotations

from alembic import op

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("UPDATE safety_event SET reason = 'protective_stop' WHERE reason = 'estop'")


def downgrade() -> None:
    op.execute("UPDATE safety_event SET reason = 'estop' WHERE reason = 'protective_stop'")
