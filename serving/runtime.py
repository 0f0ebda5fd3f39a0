"""Per-process state of a replica that the routes, the ASGI error guard and the OpenAPI builder
share. It lives in its own module because Ray Serve ships the deployment class and a frozen copy
of its FastAPI app by value: globals of serving.app seen from the class would be copies, a
module is always the one the replica imported."""
from __future__ import annotations

#: internal_errors: requests answered 500 by this process; metric: the Serve Counter, if any.
COUNTERS: dict = {"internal_errors": 0, "metric": None}
#: config: the replica's ServeConfig (the schema states its limits); schema: the built schema.
SCHEMA: dict = {"config": None, "schema": None}
