"""The route table in :mod:`service.api`'s docstring is the app's: every route listed, nothing else."""
from __future__ import annotations

import re

from fastapi.routing import APIRoute

import service.api
from service.api.app import ROUTERS

_ROW = re.compile(r"^\s+(GET|POST|PUT|PATCH|DELETE)\s+(/\S*)\s+(none|metrics|robot|operator|admin)\s+\S", re.M)


def _documented() -> set[tuple[str, str]]:
    return {(method, path) for method, path, _ in _ROW.findall(service.api.__doc__ or "")}


def _served() -> set[tuple[str, str]]:
    return {(method, prefix + route.path) for router, prefix in ROUTERS for route in router.routes
            if isinstance(route, APIRoute) for method in route.methods if method != "HEAD"}


def test_the_docstring_lists_every_route_of_the_app_and_no_other():
    documented, served = _documented(), _served()
    assert len(served) > 20
    assert sorted(served - documented) == [], "add these routes to service/api/__init__.py's table"
    assert sorted(documented - served) == [], "the table in service/api/__init__.py lists routes the app lacks"

