"""Live robot sessions: who is localizing on which map, with which techniques, recent answers."""
from __future__ import annotations

from fastapi import APIRouter

from ...ops import sessions as session_ops
from ..deps import Operator, Ops
from ..schemas import Problem, SessionList, SessionOut

router = APIRouter(prefix="/sessions", tags=["sessions"], responses={401: {"model": Problem}, 403: {"model": Problem}})


@router.get("", response_model=SessionList, summary="List live robot sessions")
def list_sessions(_: Operator, ops: Ops) -> SessionList:
    return SessionList(sessions=[SessionOut(**info) for info in session_ops.list_live(ops)])
