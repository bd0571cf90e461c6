"""`JsonInput`: the base of every model a client sends as JSON (the API's request bodies, the
simulated faults). A number is a JSON number and a boolean a JSON boolean, as the published schema
says: `true` is not taken for 1, `"3"` not for 3, `0` not for false.

Pydantic's lax mode takes all three, so a client that sent a boolean by mistake was answered as if
it had sent a number, and the schema and the server disagreed on what is valid. Here every integer,
number and boolean in the model's validation schema is made strict (a number still takes an
integer, as JSON does); strings, arrays, enumerations and date-times stay as they were."""

from __future__ import annotations

import copy
from typing import Any

from pydantic import BaseModel, GetCoreSchemaHandler
from pydantic_core import CoreSchema

_STRICT = ("int", "float", "bool")


def _strict_scalars(node: Any) -> None:
    if isinstance(node, dict):
        if node.get("type") in _STRICT:
            node["strict"] = True
        for value in node.values():
            _strict_scalars(value)
    elif isinstance(node, list | tuple):
        for value in node:
            _strict_scalars(value)


class JsonInput(BaseModel):
    @classmethod
    def __get_pydantic_core_schema__(
        cls, source: type[BaseModel], handler: GetCoreSchemaHandler, /
    ) -> CoreSchema:
        # A copy: the schemas of nested models may be shared with their own classes.
        schema = copy.deepcopy(handler(source))
        _strict_scalars(schema)
        return schema
