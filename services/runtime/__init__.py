"""Runtime for the services: router, supervisor (``nbv up``), status, service runner, echo."""
