"""Who a caller is: a named person or system with a role, where it is (Local or Remote), its
address, and the credential it came by.

Every key belongs to a name ("A. Operator", "MES line 3"), and so does every session made from it
(by the key, or by the person's PIN at a local station). The dependencies in `app.api.deps` put the
caller's `Principal` on `request.state.principal`, where the audit log and the routes read it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from app.services.control import Location
from app.tables import Role


class Via(enum.StrEnum):
    KEY = "key"  # an API key in X-API-Key or Authorization: Bearer (always Remote)
    SESSION = "session"  # the session cookie (Local only from a local station)
    TICKET = "ticket"  # a websocket's single-use ticket
    STATION = "station"  # nobody signed in at a local station (the STOP only)
    OPEN = "open"  # authentication is off (a local demo)


@dataclass(frozen=True)
class Principal:
    name: str  # the person or system the credential belongs to
    role: Role
    location: Location | None  # None: authentication is off, which holds control anywhere
    address: str  # the client's address (past trusted proxies)
    via: Via
    key_id: int | None = None  # the ApiKey row the credential comes from
    station: str | None = None  # the local station's name, where the caller is at one

    @property
    def where(self) -> str:
        """Local or Remote and the address, as the audit log and events say it."""
        side = self.location.value if self.location is not None else "open"
        # A station named by its token ("kiosk 1"), not one named by its address.
        named = self.station and self.address not in self.station
        at = f"{self.station}, {self.address}" if named else self.address
        return f"{side} ({at})"


OPEN_NAME = "anyone (authentication off)"
