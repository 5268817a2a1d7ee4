"""API keys (admin only): list, create, revoke.

A listing shows each key's prefix, scope, name and times, never the key or its hash; a new key is
shown once, in the answer that creates it. A revoked key fails every new call at once over HTTP
(each request verifies its key) and within ``key_cache_s`` over gRPC, open streams included.
"""
from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Path, status
from pydantic import BaseModel, Field

from ...auth import KeyInfo
from ...ops import keys as key_ops
from ..deps import Admin, Ops
from ..schemas import Problem

router = APIRouter(prefix="/keys", tags=["keys"], responses={401: {"model": Problem}, 403: {"model": Problem}})

Prefix = Annotated[str, Path(min_length=1, max_length=64, description="the key's 8-character prefix")]


class KeyOut(BaseModel):
    prefix: str
    scope: Literal["metrics", "robot", "operator", "admin"]
    name: str
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None
    revoked: bool

    @classmethod
    def of(cls, info: KeyInfo) -> KeyOut:
        return cls(**info.to_dict())


class KeyList(BaseModel):
    keys: list[KeyOut]


class KeyCreate(BaseModel):
    scope: Literal["metrics", "robot", "operator", "admin"]
    name: str = Field(min_length=1, max_length=200, description="who or what holds the key, e.g. 'robot-17'")


class KeyCreated(KeyOut):
    key: str = Field(description="the key itself: shown this once, store it now")


class KeyRevoked(KeyOut):
    revoked_now: bool = Field(description="false if the key was already revoked")


@router.get("", response_model=KeyList, summary="List API keys (never the keys themselves)")
def list_keys(_: Admin, ops: Ops) -> KeyList:
    return KeyList(keys=[KeyOut.of(info) for info in key_ops.list_keys(ops)])


@router.post("", status_code=status.HTTP_201_CREATED, response_model=KeyCreated,
             responses={400: {"model": Problem}}, summary="Create an API key (shown once)")
def create_key(request: KeyCreate, _: Admin, ops: Ops) -> KeyCreated:
    plaintext, info = key_ops.create(ops, request.scope, request.name)
    return KeyCreated(key=plaintext, **info.to_dict())


@router.post("/{prefix}/revoke", response_model=KeyRevoked,
             responses={400: {"model": Problem}, 404: {"model": Problem}}, summary="Revoke an API key")
def revoke_key(prefix: Prefix, _: Admin, ops: Ops) -> KeyRevoked:
    now, info = key_ops.revoke(ops, prefix)
    return KeyRevoked(revoked_now=now, **info.to_dict())
