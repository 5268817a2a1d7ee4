"""Live robot sessions: who is localizing on which map, with which techniques, recent answers.

A server's own sessions are in its :class:`~service.serving.sessions.SessionRegistry`
(``OpsContext.live``); every server publishes them to the database (:mod:`service.db.live`), which
:attr:`OpsContext.sessions_on` reads for the deletes.
"""
from __future__ import annotations

from typing import Any

from .context import OpsContext


def list_live(ops: OpsContext) -> list[dict[str, Any]]:
    """This server's live sessions, as :meth:`~service.serving.sessions.Session.info` describes each
    (none in a process that serves no robots)."""
    return [] if ops.live is None else [session.info() for session in ops.live.list()]
