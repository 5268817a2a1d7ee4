"""A localization run as an MCAP file with Foxglove's schemas, so it opens in Foxglove as it is.

One :meth:`RunWriter.write` per answered frame, at the frame's time stamp, on these topics:

====================================  ==========================  =============================================
topic                                 schema                      what
====================================  ==========================  =============================================
``/vprloc/query/image``               ``foxglove.CompressedImage``  the query frame as sent (JPEG/PNG/WebP; other
                                                                  images are written as PNG)
``/vprloc/match``                     JSON (jsonschema)           the answer: place, technique, confidence,
                                                                  reliable, active subset, latency (or the
                                                                  frame's error)
``/vprloc/match/pose``                ``foxglove.PoseInFrame``    the matched place's pose (xyz maps)
``/vprloc/match/fix``                 ``foxglove.LocationFix``    the matched place's position (geo maps)
``/vprloc/estimate/pose`` / ``fix``   as above                    the robot's estimated position: the matched
                                                                  place of the latest *reliable* answer, held
                                                                  until the next one
``/vprloc/query/pose`` / ``fix``      as above                    the query's own pose, when it is known
====================================  ==========================  =============================================

The file is written under a temporary name beside the target and renamed when :meth:`RunWriter.close`
finishes it (whole or nothing: a failed run leaves no half file).
"""
from __future__ import annotations

import json
import os
import secrets
from os import PathLike
from pathlib import Path
from typing import Any

import cv2

from ..vpr.images import decode_image, sniff_format

IMAGE_TOPIC = "/vprloc/query/image"
MATCH_TOPIC = "/vprloc/match"
MATCH_POSE, ESTIMATE_POSE, QUERY_POSE = "/vprloc/match/pose", "/vprloc/estimate/pose", "/vprloc/query/pose"
MATCH_FIX, ESTIMATE_FIX, QUERY_FIX = "/vprloc/match/fix", "/vprloc/estimate/fix", "/vprloc/query/fix"
CAMERA_FRAME = "camera"
_FORMATS = {"JPEG": "jpeg", "PNG": "png", "WEBP": "webp"}

#: The JSON schema of ``/vprloc/match`` messages.
MATCH_SCHEMA: dict[str, Any] = {
    "title": "vprloc.Match", "type": "object",
    "properties": {
        "seq": {"type": "integer"}, "place_index": {"type": "integer"}, "place_name": {"type": "string"},
        "technique": {"type": "string"}, "confidence": {"type": "number"}, "reliable": {"type": "boolean"},
        "reselected": {"type": "boolean"}, "active": {"type": "array", "items": {"type": "string"}},
        "latency_ms": {"type": "number"}, "error": {"type": "string"}, "message": {"type": "string"},
        "map": {"type": "string"}, "map_version": {"type": "integer"},
    },
}
_MATCH_KEYS = ("seq", "place_index", "place_name", "technique", "confidence", "reliable", "reselected", "active",
               "latency_ms", "error", "message")


class RunWriter:
    """Writes one run (see the module docstring); a context manager that finishes the file on a clean
    exit and removes it on an exception."""

    def __init__(self, path: str | PathLike[str], map_name: str = "", map_version: int = 0) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")
        self._fh = open(self._tmp, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="vprloc")
        self._writer.add_metadata("vprloc", {"map": map_name, "map_version": str(map_version)})
        self.map_name, self.map_version = map_name, int(map_version)
        self._channels: dict[str, int] = {}
        self._estimate: dict[str, Any] | None = None
        self.frames = 0

    def _channel(self, topic: str, message_class: Any = None) -> int:
        if topic not in self._channels:
            if message_class is None:  # the JSON answer channel
                schema = self._writer.register_schema("vprloc.Match", "jsonschema", json.dumps(MATCH_SCHEMA).encode())
                self._channels[topic] = self._writer.register_channel(topic, "json", schema)
            else:
                from mcap_protobuf.schema import register_schema

                schema = register_schema(self._writer, message_class)
                self._channels[topic] = self._writer.register_channel(topic, "protobuf", schema)
        return self._channels[topic]

    def _add(self, topic: str, stamp_ns: int, data: bytes, message_class: Any = None) -> None:
        self._writer.add_message(self._channel(topic, message_class), log_time=stamp_ns, data=data,
                                 publish_time=stamp_ns, sequence=self.frames)

    def write(self, stamp_ns: int, image: Any, answer: dict[str, Any],
              query_pose: dict[str, Any] | None = None) -> None:
        """One answered frame: ``image`` (image file bytes, a numpy image, or None), the answer dict
        (:func:`service.client.answer_dict`'s shape, ``pose`` included) and the query's own pose dict."""
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        stamp_ns = int(stamp_ns)
        if image is not None:
            data, fmt = _image_file(image)
            msg = CompressedImage(frame_id=CAMERA_FRAME, data=data, format=fmt)
            msg.timestamp.FromNanoseconds(stamp_ns)
            self._add(IMAGE_TOPIC, stamp_ns, msg.SerializeToString(), CompressedImage)
        shown = {k: answer[k] for k in _MATCH_KEYS if answer.get(k) is not None}
        shown.update(map=self.map_name, map_version=self.map_version)
        self._add(MATCH_TOPIC, stamp_ns, json.dumps(shown).encode())
        pose = answer.get("pose")
        if pose is not None:
            self._pose(MATCH_POSE, MATCH_FIX, stamp_ns, pose)
            if answer.get("reliable"):
                self._estimate = pose
        if self._estimate is not None:
            self._pose(ESTIMATE_POSE, ESTIMATE_FIX, stamp_ns, self._estimate)
        if query_pose is not None:
            self._pose(QUERY_POSE, QUERY_FIX, stamp_ns, query_pose)
        self.frames += 1

    def _pose(self, pose_topic: str, fix_topic: str, stamp_ns: int, pose: dict[str, Any]) -> None:
        from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        if "latitude" in pose:
            fix = LocationFix(frame_id=str(pose.get("frame_id") or ""), latitude=pose["latitude"],
                              longitude=pose["longitude"], altitude=pose.get("altitude", 0.0))
            fix.timestamp.FromNanoseconds(stamp_ns)
            self._add(fix_topic, stamp_ns, fix.SerializeToString(), LocationFix)
            return
        msg = PoseInFrame(frame_id=str(pose.get("frame_id") or ""))
        msg.timestamp.FromNanoseconds(stamp_ns)
        p = pose["position"]
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = p["x"], p["y"], p["z"]
        q = pose.get("orientation") or {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = q["x"], q["y"], q["z"], q["w"]
        self._add(pose_topic, stamp_ns, msg.SerializeToString(), PoseInFrame)

    def close(self) -> None:
        """Finish the file and put it in place."""
        self._writer.finish()
        self._fh.close()
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the unfinished file."""
        self._fh.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _image_file(image: Any) -> tuple[bytes, str]:
    """(bytes, Foxglove format) of a frame: JPEG, PNG and WebP files as they are, anything else as PNG."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        fmt = sniff_format(data)
        if fmt in _FORMATS:
            return data, _FORMATS[fmt]
        image = decode_image(data, what="query frame")
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("cannot encode the query frame as PNG")
    return buf.tobytes(), "png"
