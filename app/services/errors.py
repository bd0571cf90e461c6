"""The services' errors; the API answers them as 404 and 409 with their message."""


class NotFound(Exception):
    """No such resource (HTTP 404)."""


class Conflict(Exception):
    """The request does not fit the cell's or the record's state (HTTP 409)."""
