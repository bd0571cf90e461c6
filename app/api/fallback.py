"""What no route took: under /api/, a 405 whose `Allow` lists every method the path has (or a 404
if no route has the path); everywhere else, the console's files.

Starlette answers a method a path lacks from the first route whose path matches, so a path with a
route per method (GET and POST /control) advertised one of them; and a request no route took fully
fell through to the console's catch-all mount, which advertised its own GET and HEAD for API paths
that have neither (POST /autonomous)."""

from __future__ import annotations

from fastapi.routing import iter_route_contexts
from starlette.responses import JSONResponse
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.limits import API_PREFIX


class ApiFallback:
    def __init__(self, routes: list[BaseRoute], files: ASGIApp) -> None:
        self._routes = routes  # the app's own list: routes added later are seen too
        self._files = files

    def methods_of(self, scope: Scope) -> list[str]:
        """Every method some route offers on this request's path, sorted."""
        found: set[str] = set()
        for route in iter_route_contexts(self._routes):  # as included, with their prefixes
            methods = route.methods
            if methods and route.matches(scope)[0] in (Match.FULL, Match.PARTIAL):
                found |= methods
        return sorted(found)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "")
        if scope["type"] != "http" or not path.startswith(API_PREFIX):
            await self._files(scope, receive, send)
            return
        methods = self.methods_of(scope)
        if methods:
            allow = ", ".join(methods)
            answer = JSONResponse(
                {"detail": f"{scope['method']} is not a method of {path}; it has {allow}"},
                status_code=405,
                headers={"Allow": allow},
            )
        else:
            answer = JSONResponse({"detail": f"no route {path}"}, status_code=404)
        await answer(scope, receive, send)
