"""A place's pose between its dict form (:meth:`service.vpr.poses.Poses.pose`, what the localizer
answers) and the wire's ``PlacePose`` message; used by the server and the Python client alike."""
from __future__ import annotations

from typing import Any

from .gen.vprloc.v1 import localization_pb2 as pb


def pose_message(pose: dict[str, Any]) -> pb.PlacePose:
    """The ``PlacePose`` of a pose dict: ``{"frame_id", "position": {x, y, z}[, "orientation":
    {x, y, z, w}]}`` or ``{"frame_id", "latitude", "longitude", "altitude"}``."""
    msg = pb.PlacePose(frame_id=str(pose.get("frame_id") or ""))
    if "latitude" in pose:
        msg.geo.CopyFrom(pb.GeoPoint(latitude=pose["latitude"], longitude=pose["longitude"],
                                     altitude=pose.get("altitude", 0.0)))
    else:
        msg.point.CopyFrom(pb.Point(**pose["position"]))
    if pose.get("orientation") is not None:
        msg.orientation.CopyFrom(pb.Quaternion(**pose["orientation"]))
    return msg


def pose_dict(msg: pb.PlacePose) -> dict[str, Any]:
    """The dict form of a ``PlacePose`` (the inverse of :func:`pose_message`)."""
    out: dict[str, Any] = {"frame_id": msg.frame_id}
    if msg.WhichOneof("position") == "geo":
        out.update(latitude=msg.geo.latitude, longitude=msg.geo.longitude, altitude=msg.geo.altitude)
    else:
        out["position"] = {"x": msg.point.x, "y": msg.point.y, "z": msg.point.z}
    if msg.HasField("orientation"):
        q = msg.orientation
        out["orientation"] = {"x": q.x, "y": q.y, "z": q.z, "w": q.w}
    return out
