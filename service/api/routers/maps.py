"""Maps and map versions: upload a reference traversal (zip or image list), list, read, delete.

Each route is a use case of :mod:`service.ops.maps` / :mod:`service.ops.versions`; here the upload's
parts are read and checked (:mod:`service.api.uploads`) and the answers shaped.
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path as FilePath
from typing import Annotated

from fastapi import APIRouter, File, Form, Path, Response, UploadFile, status
from fastapi.concurrency import run_in_threadpool

from ...ops import maps as map_ops
from ...ops import versions as version_ops
from ...vpr.poses import read_poses_csv
from ..deps import Ctx, Ops, Operator, Reader
from ..schemas import MAP_NAME, MapList, MapOut, Problem, VersionOut
from ..uploads import UploadRejected, collect_images, read_parts, read_uploaded_recording, save_recording

router = APIRouter(prefix="/maps", tags=["maps"], responses={401: {"model": Problem}, 403: {"model": Problem}})

MapName = Annotated[str, Path(pattern=MAP_NAME, description="map name: a-z 0-9 _ . - (1-64)")]
VersionNumber = Annotated[int, Path(ge=1, le=2**31 - 1)]


def parse_place_names(text: str | None) -> list[str] | None:
    """Place names as a JSON list of strings or one name per line; None when not given."""
    if text is None or not text.strip():
        return None
    if text.lstrip().startswith("["):
        try:
            names = json.loads(text)
        except json.JSONDecodeError as err:
            raise UploadRejected(400, f"place_names: not valid JSON ({err})") from err
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise UploadRejected(400, "place_names: expected a JSON list of strings")
        return names
    return [line.strip() for line in text.splitlines() if line.strip()]


@router.get("", response_model=MapList, summary="List maps and their versions")
def list_maps(_: Reader, ops: Ops) -> MapList:
    return MapList(maps=[MapOut.of(state) for state in map_ops.list_all(ops)])


@router.get("/{name}", response_model=MapOut, responses={404: {"model": Problem}}, summary="Read a map")
def read_map(name: MapName, _: Reader, ops: Ops) -> MapOut:
    return MapOut.of(map_ops.read(ops, name))


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={404: {"model": Problem}, 409: {"model": Problem}},
               summary="Delete a map and all its versions")
def delete_map(name: MapName, _: Operator, ops: Ops) -> Response:
    """409 with the reason while a version serves a live session (on this server or any other that
    publishes its sessions to the database), has a queued or running job, or is being trained."""
    map_ops.delete(ops, name)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.post(
    "/{name}/versions", status_code=status.HTTP_201_CREATED, response_model=VersionOut,
    responses={400: {"model": Problem}, 413: {"model": Problem}},
    summary="Upload a reference traversal as a new version of the map (created if new)",
    description="Send the images as repeated `files` parts and/or one zip `archive` (route order is "
                "filename order; `poses`: a CSV of one pose per image), or a robot recording as `recording` "
                "(a ROS 1 .bag, an .mcap of ROS 2 CDR messages, a ROS 2 .db3, or a ROS 2 bag folder's files "
                "as repeated parts) with its `image_topic` and optionally `pose_topic` and `every`. Every "
                "image (every message's, for a recording) is validated against the upload limits before "
                "anything is stored.",
)
async def create_version(
    name: MapName,
    principal: Operator,
    ctx: Ctx,
    ops: Ops,
    files: Annotated[list[UploadFile] | None, File(description="reference images")] = None,
    archive: Annotated[UploadFile | None, File(description="a zip of reference images")] = None,
    place_names: Annotated[str | None, Form(description="JSON list of names or one per line")] = None,
    description: Annotated[str, Form(max_length=2000)] = "",
    extends: Annotated[int | None, Form(ge=1, description="a ready version whose places come first: the new "
                                        "version is that one grown by the uploaded places, and training "
                                        "it appends them where a technique can")] = None,
    poses: Annotated[UploadFile | None, File(description="with images: a CSV of one pose per image")] = None,
    recording: Annotated[list[UploadFile] | None, File(description="a recording file, or a ROS 2 bag "
                                                                   "folder's files")] = None,
    image_topic: Annotated[str | None, Form(max_length=256, description="the recording's camera topic")] = None,
    pose_topic: Annotated[str | None, Form(max_length=256, description="the recording's pose topic")] = None,
    every: Annotated[str | None, Form(max_length=32, description="keep a frame every 0.5s / 2m")] = None,
) -> VersionOut:
    limits = ctx.upload_limits
    parts = await read_parts(files)
    archive_bytes = await archive.read() if archive is not None else None
    names = parse_place_names(place_names)
    place_poses = None
    if recording:
        if parts or archive_bytes is not None or poses is not None:
            raise UploadRejected(400, "give either images (files, archive, poses) or a recording, not both")
        if not image_topic:
            raise UploadRejected(400, "a recording needs its image_topic")
        traversal = await run_in_threadpool(_read_recording, ctx, await read_parts(recording), image_topic,
                                            pose_topic, every, principal.key_id)
        images, place_poses = traversal.images(), traversal.poses
        names = names or traversal.qualified_names()
        if not description and extends is None:
            description = f"{traversal.source} ({traversal.format}), {image_topic}"[:2000]
    else:
        if image_topic or pose_topic or every:
            raise UploadRejected(400, "image_topic, pose_topic and every apply to a recording upload")
        images = await run_in_threadpool(collect_images, parts, archive_bytes, limits, "map upload",
                                         ctx.decoders, principal.key_id)
        if poses is not None:
            text = (await poses.read()).decode("utf-8-sig", errors="replace")
            place_poses = read_poses_csv(None, [n for n, _ in images], text=text)
    info = await run_in_threadpool(map_ops.create_version, ops, name, images, names, description, extends, place_poses)
    return VersionOut.of(info)


def _read_recording(ctx, parts: list[tuple[str, bytes]], image_topic: str, pose_topic: str | None,
                    every: str | None, key):
    """An uploaded recording read in a scratch folder, removed once read (the frames are kept)."""
    with tempfile.TemporaryDirectory(prefix="vprloc-recording-") as scratch:
        path = save_recording(parts, FilePath(scratch) / "upload", ctx.upload_limits)
        return read_uploaded_recording(path, image_topic, pose_topic, every or None, ctx.upload_limits,
                                       ctx.settings.max_frame_bytes, ctx.decoders, key)


@router.get("/{name}/versions/{version}", response_model=VersionOut, responses={404: {"model": Problem}},
            summary="Read a map version")
def read_version(name: MapName, version: VersionNumber, _: Reader, ops: Ops) -> VersionOut:
    return VersionOut.of(version_ops.read(ops, name, version))


@router.get("/{name}/versions/{version}/poses", responses={404: {"model": Problem}},
            summary="The poses of a version's places, in route order (404 when its places have none)")
def read_poses(name: MapName, version: VersionNumber, _: Reader, ops: Ops) -> dict:
    """``{"kind": "xyz" | "geo", "frame_id", "position": [[x, y, z] | [lat, lon, alt], ...],
    "orientation": [[x, y, z, w], ...] | null}``, one row per place."""
    return version_ops.poses(ops, name, version).to_json()


@router.delete("/{name}/versions/{version}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
               responses={404: {"model": Problem}, 409: {"model": Problem}}, summary="Delete a map version")
def delete_version(name: MapName, version: VersionNumber, _: Operator, ops: Ops) -> Response:
    """409 with the reason while it serves a live session, has a queued or running job, or is being trained."""
    version_ops.delete(ops, name, version)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
