"""The server's one settings object (built in the lifespan, never at import)."""

from __future__ import annotations

import enum
import json
from ipaddress import ip_network
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

VIEWER_HOST = "127.0.0.1"  # viser's port: loopback only, reached through the app's proxy


class PacingSetting(enum.StrEnum):
    LIVE = "live"
    HEADLESS = "headless"


class BackendSetting(enum.StrEnum):
    """Which cell app/assembly.py builds: the MuJoCo simulation, or (not built yet) a UR over
    RTDE with ATI Net F/T sensors."""

    SIM = "sim"
    HARDWARE = "hardware"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="POLISHCELL_", extra="forbid")

    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)
    data_dir: Path = Path("data")
    database_url: str | None = Field(
        default=None, description="SQLAlchemy URL; default a SQLite file in data_dir"
    )
    backend: BackendSetting = Field(
        default=BackendSetting.SIM,
        description="the cell: sim (the MuJoCo simulation) or hardware (not built yet)",
    )
    pacing: PacingSetting = PacingSetting.LIVE
    control_hz: float = Field(default=500.0, ge=125.0, le=1000.0)
    surface: str = "whiteboard"
    seed: int = 0
    cell_id: str = Field(
        default="cell-1",
        min_length=1,
        max_length=64,
        pattern=r"^[A-Za-z0-9_.:-]+$",
        description="the cell's name in the audit log: one hash chain per cell",
    )
    cell_socket: Path | None = Field(
        default=None,
        description="the cell process's Unix socket; default <runtime dir>/polishcell-<uid>/"
        "<cell_id>.sock. A server attaches to a cell already listening there (`polishcell "
        "cell`), or starts its own",
    )
    cell_heartbeat_s: float = Field(
        default=0.25,
        ge=0.05,
        le=10.0,
        description="the cell stops motion and latches a fault when the server's heartbeat has "
        "not come for this long (a hung server)",
    )
    cell_orphan_s: float = Field(
        default=60.0,
        ge=0.5,
        le=86400.0,
        description="a cell left without a server waits this long for one, then exits",
    )
    cell_realtime: bool = Field(
        default=True,
        description="the live cell asks for SCHED_FIFO and a core of its own (it falls back "
        "with a warning where it may not)",
    )
    cell_start_timeout_s: float = Field(
        default=120.0, gt=0.0, le=600.0, description="how long a new cell may take to start"
    )
    audit_head_log_s: float = Field(
        default=60.0,
        gt=0.0,
        le=86400.0,
        description="how often the audit chain's head (seq and hash) is written to the server's "
        "log, so that deleting the newest entries together with the head is found",
    )
    chunk_s: float = Field(default=0.25, gt=0.0, le=5.0, description="sample chunk length")
    session_ttl_s: float = Field(default=12 * 3600, gt=0)
    auth: bool = Field(default=True, description="off only for a local demo without keys")
    viewer: bool = Field(default=True, description="serve the viser 3D view under /viewer/")
    viewer_host: str = Field(
        default=VIEWER_HOST,
        description="viser's own port has no authentication: it binds 127.0.0.1 only, and "
        "browsers reach the view through the app under /viewer/",
    )
    viewer_port: int = Field(default=8080, ge=1, le=65535)
    allowed_origins: list[str] = Field(
        default_factory=list,
        description="browser origins (scheme://host[:port]) whose pages may open the 3D view's "
        "websocket; empty: only pages served by the app itself (the request's own host)",
    )
    db_threads: int = Field(
        default=4,
        ge=1,
        le=32,
        description="threads for blocking database and file work (anyio's default is 40, which "
        "would compete with the control thread for the GIL)",
    )
    key_cache_s: float = Field(
        default=2.0,
        ge=0.0,
        le=60.0,
        description="how long a checked API key is trusted before the database is asked again "
        "(a revoked key is refused at most this long after revocation)",
    )
    shutdown_grace_s: int = Field(
        default=2, ge=1, le=30, description="seconds open connections get on SIGTERM"
    )
    max_body_bytes: int = Field(
        default=1024 * 1024,
        ge=1024,
        le=1024**3,
        description="largest request body accepted; a larger one is answered 413 before it is "
        "read (by its Content-Length) or as soon as it streams past the limit",
    )
    cookie_secure: bool = Field(
        default=False,
        description="mark the session cookie Secure (browsers send it over HTTPS only): on for "
        "a deployment behind TLS",
    )
    trusted_proxies: list[str] = Field(
        default_factory=list,
        description="reverse proxies (IP addresses or CIDR networks) whose X-Forwarded-For names "
        "the client; from any other peer the header is ignored and the peer is the client",
    )
    auth_free_failures: int = Field(
        default=5,
        ge=1,
        le=1000,
        description="failed authentications from one client address within auth_failure_window_s "
        "answered at once; each further one waits before its 401",
    )
    auth_failure_window_s: float = Field(
        default=60.0,
        gt=0.0,
        le=86400.0,
        description="a client address's failures are forgotten this long after its last one",
    )
    auth_delay_s: float = Field(
        default=0.25, gt=0.0, le=60.0, description="the wait of the first slowed failure"
    )
    auth_delay_max_s: float = Field(
        default=5.0,
        gt=0.0,
        le=60.0,
        description="the longest wait (each slowed failure waits twice the one before, up to this)",
    )
    auth_clients_tracked: int = Field(
        default=10_000,
        ge=16,
        le=1_000_000,
        description="client addresses whose failures are remembered (the least recent are "
        "forgotten first)",
    )
    # Bounded work: beyond each bound a start is answered 429 (a socket closed with 1013).
    training_queue: int = Field(
        default=4,
        ge=0,
        le=100,
        description="training runs that may wait behind the one that trains (one at a time)",
    )
    report_queue: int = Field(
        default=4,
        ge=0,
        le=100,
        description="use-case reports that may wait behind the one that runs (one at a time)",
    )
    work_order_queue: int = Field(
        default=50,
        ge=1,
        le=10_000,
        description="work orders not yet ended (waiting or running) at once",
    )
    ws_clients_max: int = Field(
        default=32,
        ge=1,
        le=10_000,
        description="telemetry and event websockets open at once, in all",
    )
    ws_clients_per_key: int = Field(
        default=8,
        ge=1,
        le=10_000,
        description="telemetry and event websockets open at once per credential (an API key "
        "and the sessions made from it; the client's address without one)",
    )

    local_stations: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["127.0.0.1"],
        description="the screens at the cell: addresses or CIDR networks, comma-separated (JSON "
        "list also taken); a browser session from one of them is Local, from anywhere else "
        "Remote; a request with an API key is always Remote",
    )
    station_tokens: Literal["network", "always", "never"] = Field(
        default="network",
        description="when a local station also needs its token (`polishcell stations add`): "
        "network (an address beyond loopback), always, or never",
    )
    console_lock_s: float = Field(
        default=600.0,
        gt=0.0,
        le=86400.0,
        description="a browser session without a command or the operator's touch for this long "
        "is locked: it still reads, and the STOP works, but commands need the PIN (or key) again",
    )
    local_absent_s: float = Field(
        default=60.0,
        gt=0.0,
        le=86400.0,
        description="Remote may take control from Local only when no Local session has been seen "
        "for this long and no run is active",
    )
    tls_certfile: Path | None = Field(
        default=None, description="serve HTTPS with this certificate (PEM); with tls_keyfile"
    )
    tls_keyfile: Path | None = Field(default=None, description="the certificate's private key")

    @field_validator("control_hz")
    @classmethod
    def _whole_steps(cls, v: float) -> float:
        if abs(1000.0 / v - round(1000.0 / v)) > 1e-9:
            raise ValueError(
                f"control rate must give a whole number of 1 ms physics steps per tick, got {v}"
            )
        return v

    @field_validator("viewer_host")
    @classmethod
    def _viewer_on_loopback(cls, v: str) -> str:
        if v != VIEWER_HOST:
            raise ValueError(
                f"the 3D view's own port has no authentication and binds {VIEWER_HOST} only "
                f"(browsers reach it through the app under /viewer/), got {v!r}"
            )
        return v

    @field_validator("allowed_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        out = []
        for origin in v:
            o = origin.strip().lower().rstrip("/")
            parts = urlsplit(o)
            if parts.scheme not in ("http", "https") or not parts.netloc or parts.path:
                raise ValueError(
                    f"an origin is scheme://host[:port] (http or https), got {origin!r}"
                )
            out.append(o)
        return out

    @field_validator("local_stations", mode="before")
    @classmethod
    def _stations_text(cls, v: object) -> object:
        if isinstance(v, str):
            text = v.strip()
            if text.startswith("["):
                return json.loads(text)
            return [part for part in (p.strip() for p in text.split(",")) if part]
        return v

    @field_validator("local_stations")
    @classmethod
    def _stations(cls, v: list[str]) -> list[str]:
        out = []
        for station in v:
            try:
                out.append(str(ip_network(station.strip(), strict=False)))
            except ValueError:
                raise ValueError(
                    f"a local station is an IP address or a CIDR network, got {station!r}"
                ) from None
        return out

    @field_validator("trusted_proxies")
    @classmethod
    def _proxies(cls, v: list[str]) -> list[str]:
        out = []
        for proxy in v:
            try:
                out.append(str(ip_network(proxy.strip(), strict=False)))
            except ValueError:
                raise ValueError(
                    f"a trusted proxy is an IP address or a CIDR network, got {proxy!r}"
                ) from None
        return out

    @model_validator(mode="after")
    def _delays(self) -> Settings:
        if (self.tls_certfile is None) != (self.tls_keyfile is None):
            raise ValueError("TLS needs both tls_certfile and tls_keyfile, or neither")
        if self.auth_delay_max_s < self.auth_delay_s:
            raise ValueError(
                f"auth_delay_max_s ({self.auth_delay_max_s:g} s) is below auth_delay_s "
                f"({self.auth_delay_s:g} s)"
            )
        return self

    def db_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'polishcell.db').resolve()}"
