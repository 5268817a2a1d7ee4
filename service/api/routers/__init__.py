"""One router per domain, all mounted under ``/api/v1`` by :func:`service.api.create_app`."""
