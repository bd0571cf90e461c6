"""`JsonInput`: the base of every model a client sends as JSON (the API's request bodies, the
simulated faults). A number is a JSON number and a boolean a JSON boolean, as the published schema
says: `true` is not taken for 1, `"3"` not for 3, `0` not for false.

Pydantic's lax mode takes all three, so a client that sent a boolean by mistake was answered as if
it had sent a number, and the schema and the server disagreed on what is valid. Here, in the model's
validation schema, every number and boolean is strict (a number still takes an integer), and an
integer takes a JSON number with no fractional part (54.0 is an integer to JSON Schema, and to
clients that write every number as a float) but no boolean or string. Strings, arrays,
enumerations and date-times stay as they were."""

from __future__ import annotations

import copy
from typing import Any

from pydantic import BaseModel, GetCoreSchemaHandler
from pydantic_core import CoreSchema, PydanticCustomError


def _json_number(value: Any) -> Any:
    """Only a number reaches the integer's own validation (which refuses a fractional part)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    return value


def _json_scalars(node: Any) -> None:
    if isinstance(node, dict):
        kind = node.get("type")
        if kind in ("float", "bool"):
            node["strict"] = True
        elif kind == "int":
            inner = dict(node)
            node.clear()
            node.update(
                type="function-before",
                function={"type": "no-info", "function": _json_number},
                schema=inner,
            )
            return
        for value in node.values():
            _json_scalars(value)
    elif isinstance(node, list | tuple):
        for value in node:
            _json_scalars(value)


class JsonInput(BaseModel):
    @classmethod
    def __get_pydantic_core_schema__(
        cls, source: type[BaseModel], handler: GetCoreSchemaHandler, /
    ) -> CoreSchema:
        # A copy: the schemas of nested models may be shared with their own classes.
        schema = copy.deepcopy(handler(source))
        _json_scalars(schema)
        return schema
