"""Live robot sessions: who is localizing on which map, with which techniques, recent answers."""
from __future__ import annotations

from fastapi import APIRouter

from ..deps import Ctx, Operator
from ..schemas import Problem, SessionList, SessionOut

router = APIRouter(prefix="/sessions", tags=["sessions"], responses={401: {"model": Problem}, 403: {"model": Problem}})


@router.get("", response_model=SessionList, summary="List live robot sessions")
def list_sessions(_: Operator, ctx: Ctx) -> SessionList:
    return SessionList(sessions=[SessionOut(**session.info()) for session in ctx.sessions.list()])
