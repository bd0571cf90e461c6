"""SQLModel tables. Schema changes go through the migrations in `app/migrations`."""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, Column, LargeBinary, Text, UniqueConstraint
from sqlmodel import Field, SQLModel


def utcnow() -> datetime:
    return datetime.now(UTC)


class RunKind(enum.StrEnum):
    DEMONSTRATION = "demonstration"
    AUTONOMOUS = "autonomous"


class RunStatus(enum.StrEnum):
    RECORDING = "recording"
    COMPLETED = "completed"
    STOPPED = "stopped"
    FAULTED = "faulted"
    INTERRUPTED = "interrupted"  # the server stopped (crashed) while it was recording


class Role(enum.IntEnum):
    VIEWER = 1
    OPERATOR = 2
    ENGINEER = 3
    ADMIN = 4


class Surface(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(index=True, unique=True, max_length=64)
    label: str = Field(default="", max_length=200)
    friction_mean: float
    friction_std: float
    friction_scale_m: float = 0.03
    friction_seed: int = 0
    contact_stiffness_n_per_m: float
    ink_removal_per_pa: float
    created_at: datetime = Field(default_factory=utcnow)
    active_model_id: int | None = Field(default=None, foreign_key="model.id")


class Run(SQLModel, table=True):
    id: int | None = Field(default=None, primary_key=True)
    kind: str = Field(index=True)
    surface_id: int = Field(foreign_key="surface.id", index=True)
    operator_label: str = Field(default="", index=True, max_length=100)
    virtual_operator: str | None = None
    status: str = Field(index=True)
    started_at: datetime = Field(default_factory=utcnow, index=True)
    ended_at: datetime | None = None
    sample_rate_hz: float
    n_samples: int = 0
    meta: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))
    cycle_stats: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))


class SampleChunk(SQLModel, table=True):
    """A few hundred ms of a run's rows, float64 little-endian, columns as `controller.record`.

    Each run's chunks are numbered 0, 1, 2, ... by the recorder; a number is stored once."""

    __table_args__ = (UniqueConstraint("run_id", "seq", name="uq_samplechunk_run_seq"),)

    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="run.id", index=True)
    seq: int
    t0_s: float
    t1_s: float
    n_rows: int
    n_cols: int
    data: bytes = Field(sa_column=Column(LargeBinary, nullable=False))


class SafetyEventRow(SQLModel, table=True):
    """A trip of the safety monitor, and the alarm it raises: acknowledged by an operator, cleared
    by the reset that ended its trip (or by a restart)."""

    __tablename__ = "safety_event"

    id: int | None = Field(default=None, primary_key=True)
    at: datetime = Field(default_factory=utcnow, index=True)
    cell_t_s: float
    reason: str = Field(index=True)
    detail: str
    backoff: bool = False
    run_id: int | None = Field(default=None, foreign_key="run.id", index=True)
    acknowledged_at: datetime | None = None
    acknowledged_by: str | None = Field(default=None, max_length=100)
    cleared_at: datetime | None = Field(default=None, index=True)  # one value per reset
    cleared_by: str | None = Field(default=None, max_length=100)
    # Shelved: not announced until `shelved_until` (a time limit is required), with the reason.
    shelved_until: datetime | None = None
    shelved_by: str | None = Field(default=None, max_length=100)
    shelved_reason: str | None = Field(default=None, max_length=300)


class InkWhen(enum.StrEnum):
    BEFORE = "before"  # as the run started
    AFTER = "after"  # as it ended


class RunInk(SQLModel, table=True):
    """The workpiece's ink map as a run started or ended, compact: the marked cells' centres in
    micrometres (int32) and the ink left on each in thousandths (uint16), zlib-compressed
    (`app.services.runs.encode_ink`)."""

    __tablename__ = "run_ink"
    __table_args__ = (UniqueConstraint("run_id", "when", name="uq_run_ink_run_when"),)

    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="run.id")  # looked up by the unique (run_id, when)
    when: str = Field(max_length=8)
    t_s: float  # cell time the map was read at
    resolution_m: float
    n_cells: int
    data: bytes = Field(sa_column=Column(LargeBinary, nullable=False))


class ApiKey(SQLModel, table=True):
    """A key, and the named person or system it belongs to. A person may also have a PIN, for
    signing in at a local station (salted PBKDF2, `app.services.auth.hash_pin`)."""

    __tablename__ = "api_key"

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(default="", max_length=100)
    kind: str = Field(default="person", max_length=16)  # "person" or "system" (the MES)
    prefix: str = Field(index=True, max_length=16)
    key_hash: str = Field(unique=True, max_length=128)
    pin_hash: str | None = Field(default=None, max_length=200)
    role: int
    created_at: datetime = Field(default_factory=utcnow)
    revoked: bool = False
    revoked_at: datetime | None = None


class Station(SQLModel, table=True):
    """A screen at the cell that reaches it over a network: its token (hashed) makes its sessions
    Local, together with its address in POLISHCELL_LOCAL_STATIONS. Revoked, it is Remote."""

    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(unique=True, max_length=64)
    token_hash: str = Field(unique=True, max_length=128)
    created_at: datetime = Field(default_factory=utcnow)
    revoked: bool = False
    revoked_at: datetime | None = None


class TrainingStatus(enum.StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    COMPLETED = "completed"
    FAILED = "failed"
    CANCELLED = "cancelled"


class TrainingRun(SQLModel, table=True):
    __tablename__ = "training_run"

    id: int | None = Field(default=None, primary_key=True)
    status: str = Field(index=True)
    features: str
    settings: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))
    run_ids: list[int] = Field(default_factory=list, sa_column=Column(JSON))
    progress: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))
    cv: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))
    # Predicted against measured F_h,n per held-out trial (GET .../predictions); large, so the
    # listing queries leave it unloaded.
    predictions: dict[str, Any] | None = Field(default=None, sa_column=Column(JSON))
    error: str = ""
    model_id: int | None = Field(default=None, foreign_key="model.id")
    created_at: datetime = Field(default_factory=utcnow)
    ended_at: datetime | None = None


class ModelRow(SQLModel, table=True):
    __tablename__ = "model"

    id: int | None = Field(default=None, primary_key=True)
    features: str
    meta: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))
    artifact: bytes = Field(sa_column=Column(LargeBinary, nullable=False))
    created_at: datetime = Field(default_factory=utcnow)


class ActivationAction(enum.StrEnum):
    ACTIVATE = "activate"
    DEACTIVATE = "deactivate"
    ROLLBACK = "rollback"


class ModelActivation(SQLModel, table=True):
    """A change of a surface's active model: which model is active after it (None after a
    deactivation), which was before, who changed it and when."""

    __tablename__ = "model_activation"

    id: int | None = Field(default=None, primary_key=True)
    surface_id: int = Field(foreign_key="surface.id", index=True)
    model_id: int | None = Field(default=None, foreign_key="model.id")
    previous_model_id: int | None = Field(default=None, foreign_key="model.id")
    action: str = Field(max_length=16)
    by: str = Field(max_length=200)
    at: datetime = Field(default_factory=utcnow, index=True)
    # Why an engineer activated a model that beats neither baseline (None: nothing overridden).
    override_reason: str | None = Field(default=None, max_length=300)


class OrderState(enum.StrEnum):
    """Job-order states in ISA-95's vocabulary (B2MML JobOrder dispatch status)."""

    WAITING = "waiting"
    RUNNING = "running"
    COMPLETED = "completed"
    ABORTED = "aborted"  # cancelled by the MES
    FAILED = "failed"


class WorkOrder(SQLModel, table=True):
    __tablename__ = "work_order"

    id: int | None = Field(default=None, primary_key=True)
    order_id: str = Field(unique=True, index=True, max_length=100)
    surface_id: int = Field(foreign_key="surface.id")
    cycles: float
    state: str = Field(index=True)
    run_id: int | None = Field(default=None, foreign_key="run.id")
    model_id: int | None = Field(default=None, foreign_key="model.id")
    result: dict[str, Any] = Field(default_factory=dict, sa_column=Column(JSON))
    error: str = ""
    created_at: datetime = Field(default_factory=utcnow)
    started_at: datetime | None = None
    ended_at: datetime | None = None


class AuditEntry(SQLModel, table=True):
    """One command that changed the cell or its data: who, from where, when, what, the outcome.

    Append-only (triggers refuse UPDATE and DELETE) and hash-chained per cell: `hash` is the
    SHA-256 of every other column and `prev_hash`, the hash of the cell's entry before
    (`app.services.audit`)."""

    __tablename__ = "audit_entry"
    __table_args__ = (UniqueConstraint("cell_id", "seq", name="uq_audit_entry_cell_seq"),)

    id: int | None = Field(default=None, primary_key=True)
    cell_id: str = Field(max_length=64)
    seq: int  # 1, 2, 3, ... per cell
    at: datetime = Field(index=True)
    who: str = Field(max_length=200)
    role: str | None = Field(default=None, max_length=16)
    location: str = Field(max_length=16)  # local, remote, open (no authentication), unknown
    address: str = Field(max_length=100)
    via: str | None = Field(default=None, max_length=16)
    action: str = Field(max_length=300)
    target: str = Field(max_length=300)
    outcome: str = Field(max_length=400)
    detail: str = Field(sa_column=Column(Text, nullable=False))  # canonical JSON text
    prev_hash: str = Field(max_length=64)
    hash: str = Field(max_length=64)


class AuditHead(SQLModel, table=True):
    """The head of a cell's audit chain: its newest entry's seq and hash. Appending locks this
    row, so that two writers never take the same seq."""

    __tablename__ = "audit_head"

    cell_id: str = Field(primary_key=True, max_length=64)
    seq: int
    hash: str = Field(max_length=64)
