"""The executor's settings as the jobs package names them: :class:`service.config.ExecutorSettings`
(beside the server's :class:`service.config.Settings`, so that the command line reads their fields
without importing the executor)."""
from __future__ import annotations

from ..config import ExecutorSettings

__all__ = ["ExecutorSettings"]
