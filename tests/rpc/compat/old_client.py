"""A robot client built only from the stubs of an earlier proto (run as its own process, so its
``vprloc/v1/localization.proto`` never meets the current one in a descriptor pool).

    python old_client.py STUBS_DIR TARGET KEY ROBOT MAP FRAME...

Streams the frames (image files) as one Localize stream, one frame in flight, with method "single"
on technique "hog", and prints one JSON line per answer: the Match's fields as that proto knows
them, and the byte length of the fields it does not know (what a newer server added).
"""
import json
import queue
import sys
from pathlib import Path

stubs, target, key, robot, map_id, *frames = sys.argv[1:]
sys.path.insert(0, stubs)

import grpc  # noqa: E402
from vprloc.v1 import localization_pb2 as pb  # noqa: E402
from vprloc.v1 import localization_pb2_grpc as pb_grpc  # noqa: E402


outbox: queue.Queue = queue.Queue()  # one frame in flight: the next is sent once the last is answered


def requests():
    yield pb.LocalizeRequest(open=pb.OpenSession(robot_id=robot, map_id=map_id, reset=True, options=pb.SessionOptions(
        techniques=["hog"], method="single")))
    for i, frame in enumerate(frames, start=1):
        outbox.get()
        yield pb.LocalizeRequest(frame=pb.Frame(seq=i, timestamp=float(i), encoded=Path(frame).read_bytes()))


assert "pose" not in pb.Match.DESCRIPTOR.fields_by_name, "these are not the old stubs"
with grpc.insecure_channel(target) as channel:
    stub = pb_grpc.LocalizationStub(channel)
    for response in stub.Localize(requests(), metadata=(("authorization", f"Bearer {key}"),)):
        outbox.put(None)
        which = response.WhichOneof("msg")
        if which != "match":
            print(json.dumps({which: str(getattr(response, which)).replace("\n", " ")}), flush=True)
            continue
        m = response.match
        values = {f.name: getattr(m, f.name) for f in m.DESCRIPTOR.fields}
        known = {k: v for k, v in values.items() if isinstance(v, (bool, int, float, str))}  # the scalar fields
        # parsed unknown fields are kept and serialized again: the bytes a copy of the known fields lacks
        copy = pb.Match(**known, active=m.active, failed=m.failed)
        unknown = len(m.SerializeToString()) - len(copy.SerializeToString())
        print(json.dumps({"match": known, "unknown_bytes": unknown}), flush=True)
