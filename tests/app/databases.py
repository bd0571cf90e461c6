"""Which database a server test runs on.

A test runs on SQLite alone unless the database changes its outcome: durability, concurrency,
migrations, uniqueness, paging. Those take `@BOTH_DATABASES` and run on PostgreSQL too (skipped,
with the reason, where 127.0.0.1:5432 is not usable).
"""

from __future__ import annotations

import pytest

BOTH_DATABASES = pytest.mark.parametrize("server", ["sqlite", "postgresql"], indirect=True)
