"""Python client for robots: stream frames, get places back.

    from service.client import LocalizationClient

    with LocalizationClient("127.0.0.1:50051", api_key) as client:
        with client.session(robot_id="robot-1", map_id="office") as session:
            for image in camera:                  # numpy uint8 image, or PNG/JPEG bytes
                match = session.localize(image)   # dict: place_index, place_name, confidence, ...,
                                                  # pose (the matched place's, None for a map without poses)

Each ``client.session`` starts a new sequence; ``client.session(..., resume=True)`` continues the robot's
previous one (within the server's session TTL, 300 s by default), as ``vprloc localize --resume`` does.

``session.localize`` sends one frame and waits for its answer (one frame in flight), which is what a
robot's control loop wants and never makes the server drop frames. ``session.send`` /
``session.receive`` decouple the two for clients that stream at a fixed rate. A frame the server
cannot use comes back as ``{"error": code, "message": ...}`` and the session goes on.

**Failover.** Given several addresses (a list, or ``"host1:50051,host2:50051"``) the client fails
over by itself: when a stream ends with UNAVAILABLE (the replica died, is draining, or another
replica holds the robot's session for a moment) ``session.localize`` reopens the robot's session on
the next address in turn (round robin, with a short backoff, for up to ``failover_s``) and sends
the frame whose answer was lost again. Replicas sharing a session store (``--session-store``)
resume the sequence where it stopped. ``session.failovers`` records each move. A single address
that is a DNS name with several records (``dns:///vprloc.internal:50051``) is balanced by gRPC's
own resolver; the same reconnect then lands on another record.
"""
from __future__ import annotations

import queue
import threading
import time
from typing import Iterator

import cv2
import grpc
import numpy as np

from .rpc.gen.vprloc.v1 import localization_pb2 as pb
from .rpc.gen.vprloc.v1 import localization_pb2_grpc as pb_grpc
from .rpc.poses import pose_dict

_END = object()


def encode_frame(image, seq: int, timestamp: float | None = None, jpeg_quality: int = 90) -> pb.Frame:
    """A Frame message from PNG/JPEG bytes, or from a numpy image (grayscale sent raw, colour as JPEG)."""
    ts = time.time() if timestamp is None else timestamp
    if isinstance(image, (bytes, bytearray, memoryview)):
        return pb.Frame(seq=seq, timestamp=ts, encoded=bytes(image))
    arr = np.asarray(image)
    if arr.dtype == np.uint8 and arr.ndim == 2:
        h, w = arr.shape
        return pb.Frame(seq=seq, timestamp=ts, raw=pb.RawImage(width=w, height=h, data=arr.tobytes()))
    ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    if not ok:
        raise ValueError("cannot encode the image as JPEG")
    return pb.Frame(seq=seq, timestamp=ts, encoded=buf.tobytes())


def answer_dict(resp: pb.LocalizeResponse) -> dict:
    which = resp.WhichOneof("msg")
    if which == "match":
        m = resp.match
        return {"seq": m.seq, "place_index": m.place_index, "place_name": m.place_name,
                "confidence": m.confidence, "technique": m.technique, "active": list(m.active),
                "reselected": m.reselected, "reliable": m.reliable, "latency_ms": m.latency_ms,
                "failed": list(m.failed), "dropped_before": m.dropped_before,
                "pose": pose_dict(m.pose) if m.HasField("pose") else None}
    if which == "error":
        return {"seq": resp.error.seq, "error": resp.error.code, "message": resp.error.message,
                "dropped_before": resp.error.dropped_before}
    raise ValueError(f"unexpected response {which}")


class StreamSession:
    """One open ``Localize`` stream."""

    def __init__(self, stub, metadata, robot_id: str, map_id: str, map_version: int = 0,
                 techniques=(), latency_budget_ms: float = 0.0, method: str = "", reset: bool | None = None,
                 timeout: float | None = None, resume: bool = False):
        """A new sequence unless ``resume`` (as `vprloc localize` without ``--resume``): the robot's
        previous session on this map is reset, so its first answers never come from the last run's
        sequence. ``resume=True`` continues it (a reconnect within the server's session TTL);
        ``reset`` (True/False) overrides both."""
        reset = (not resume) if reset is None else reset
        self._requests: queue.Queue = queue.Queue()
        open_msg = pb.OpenSession(robot_id=robot_id, map_id=map_id, map_version=map_version, reset=reset,
                                  options=pb.SessionOptions(techniques=list(techniques),
                                                            latency_budget_ms=latency_budget_ms, method=method))
        self._requests.put(pb.LocalizeRequest(open=open_msg))
        self._call = stub.Localize(self._iter_requests(), metadata=metadata, timeout=timeout)
        self._responses = iter(self._call)
        try:
            first = next(self._responses)
        except BaseException:
            self._requests.put(_END)  # the request iterator's thread ends too
            raise
        s = first.session
        self.info = {"session_id": s.session_id, "map_version": s.map_version, "n_places": s.n_places,
                     "techniques": list(s.techniques), "active": list(s.active), "resumed": s.resumed,
                     "frames": s.frames}
        self._seq = 0
        self._lock = threading.Lock()

    def _iter_requests(self) -> Iterator[pb.LocalizeRequest]:
        while True:
            item = self._requests.get()
            if item is _END:
                return
            yield item

    def send(self, image, seq: int | None = None, timestamp: float | None = None) -> int:
        """Queue one frame; returns its sequence number."""
        with self._lock:
            self._seq = self._seq + 1 if seq is None else seq
            seq = self._seq
        self._requests.put(pb.LocalizeRequest(frame=encode_frame(image, seq, timestamp)))
        return seq

    def receive(self) -> dict:
        """The next answer (blocks)."""
        return answer_dict(next(self._responses))

    def localize(self, image) -> dict:
        """Send one frame and wait for its answer."""
        self.send(image)
        return self.receive()

    def close(self) -> None:
        self._requests.put(_END)
        try:
            for _ in self._responses:
                pass
        except grpc.RpcError:
            pass

    def abandon(self) -> None:
        """Give a failed stream up without waiting for it."""
        self._requests.put(_END)
        self._call.cancel()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


#: Status codes after which a stream is reopened elsewhere: the replica is gone, draining, or briefly
#: holds no lease on the robot. Any other code is the caller's to see.
FAILOVER_CODES = frozenset({grpc.StatusCode.UNAVAILABLE})


class FailoverSession:
    """A robot's session that survives losing its server: ``localize`` reopens it on the next
    address when the stream fails with a :data:`FAILOVER_CODES` status, and re-sends the frame.

    ``failovers``: one dict per move (``seq`` of the frame that was re-sent, ``from`` / ``to``
    address, ``seconds`` without an answer, ``resumed`` as the new replica reported it).
    """

    def __init__(self, client: LocalizationClient, robot_id: str, map_id: str, failover_s: float = 30.0,
                 **options):
        self.client = client
        self.robot_id, self.map_id = robot_id, map_id
        self.options = {k: v for k, v in options.items() if k not in ("reset", "resume")}
        self.failover_s = float(failover_s)
        self.failovers: list[dict] = []
        self._seq = 0
        reset = options.get("reset")
        # the first open starts fresh unless asked to resume (as StreamSession); every failover resumes
        self.stream = self._connect(reset=(not options.get("resume", False)) if reset is None else bool(reset),
                                    first=True)
        self.info = self.stream.info

    @property
    def target(self) -> str:
        return self.client.targets[self.client.current]

    def _connect(self, reset: bool = False, first: bool = False) -> StreamSession:
        deadline = time.monotonic() + self.failover_s
        delay, tried = 0.05, 0
        while True:
            index = self.client.current
            try:
                return StreamSession(self.client.stub_at(index), self.client.metadata, self.robot_id, self.map_id,
                                     reset=reset, **self.options)
            except grpc.RpcError as exc:
                if exc.code() not in FAILOVER_CODES or time.monotonic() >= deadline:
                    raise
            tried += 1
            self.client.current = (index + 1) % len(self.client.targets)
            if tried % len(self.client.targets) == 0:  # every address refused: wait a moment, then again
                time.sleep(delay)
                delay = min(delay * 2, 1.0)

    def localize(self, image) -> dict:
        """Send one frame and wait for its answer, moving to another replica if the stream fails."""
        self._seq += 1
        seq = self._seq
        t0 = time.monotonic()
        sent_at = time.time()  # the same (seq, timestamp) on a re-send: the server steps a frame once
        while True:
            try:
                self.stream.send(image, seq=seq, timestamp=sent_at)
                return self.stream.receive()
            except (grpc.RpcError, StopIteration) as exc:
                if isinstance(exc, grpc.RpcError) and exc.code() not in FAILOVER_CODES:
                    raise
                before = self.target
                self.stream.abandon()
                self.client.current = (self.client.current + 1) % len(self.client.targets)
                self.stream = self._connect()
                self.info = self.stream.info
                self.failovers.append({"seq": seq, "from": before, "to": self.target,
                                       "seconds": time.monotonic() - t0, "resumed": self.info["resumed"],
                                       "frames": self.info["frames"]})

    def close(self) -> None:
        self.stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class LocalizationClient:
    """A channel to the server, plaintext or TLS.

    TLS is used when ``tls_ca`` (the CA bundle the server's certificate must chain to), a client
    certificate, or ``tls=True`` (the system's roots) is given; ``tls_client_cert`` / ``tls_client_key``
    identify the robot to a server that requires client certificates (mutual TLS). Each is a PEM file
    path or PEM bytes. The server's name is checked against the host in ``target``.
    """

    def __init__(self, target="127.0.0.1:50051", api_key: str | None = None, max_message_mb: int = 16,
                 *, tls_ca=None, tls_client_cert=None, tls_client_key=None, tls: bool = False):
        """``target``: one address, several (a list, or comma-separated): sessions then fail over
        (:class:`FailoverSession`)."""
        from .tls import ClientTLS, load_client_tls

        self.targets = split_targets(target)
        self._options = [
            ("grpc.max_send_message_length", max_message_mb << 20),
            ("grpc.max_receive_message_length", max_message_mb << 20),
        ]
        material = load_client_tls(tls_ca, tls_client_cert, tls_client_key)
        self.tls = material is not None or tls
        self._credentials = None
        if self.tls:
            material = material or ClientTLS()
            self._credentials = grpc.ssl_channel_credentials(root_certificates=material.ca_pem,
                                                             private_key=material.key_pem,
                                                             certificate_chain=material.cert_pem)
        self._channels: dict[int, grpc.Channel] = {}
        self.current = 0
        self.channel = self._channel(0)
        self.stub = pb_grpc.LocalizationStub(self.channel)
        self.metadata = (("authorization", f"Bearer {api_key}"),) if api_key else ()

    def _channel(self, index: int) -> grpc.Channel:
        if index not in self._channels:
            target = self.targets[index]
            self._channels[index] = (grpc.insecure_channel(target, options=self._options) if not self.tls else
                                     grpc.secure_channel(target, self._credentials, options=self._options))
        return self._channels[index]

    def stub_at(self, index: int) -> pb_grpc.LocalizationStub:
        return pb_grpc.LocalizationStub(self._channel(index))

    def session(self, robot_id: str, map_id: str, **options):
        """The robot's stream: a :class:`StreamSession` on one address, a :class:`FailoverSession`
        (same ``localize``; ``failover_s``) on several, on a ``dns:///`` name (reconnecting through
        gRPC's resolver, which may pick another record) or when ``failover_s`` is given.

        It starts a new sequence unless ``resume=True`` (the default of `vprloc localize` too, whose
        ``--resume`` is this): resuming continues the robot's session within the server's session TTL
        (``session_ttl_s``, 300 s by default). A failover always resumes on the next replica."""
        if len(self.targets) == 1 and "failover_s" not in options and not self.targets[0].startswith("dns:"):
            return StreamSession(self.stub, self.metadata, robot_id, map_id, **options)
        return FailoverSession(self, robot_id, map_id, **options)

    def localize_once(self, robot_id: str, map_id: str, image, seq: int = 1, **options) -> dict:
        req = pb.LocalizeOnceRequest(
            open=pb.OpenSession(robot_id=robot_id, map_id=map_id, options=pb.SessionOptions(**options)),
            frame=encode_frame(image, seq))
        return answer_dict(self.stub.LocalizeOnce(req, metadata=self.metadata))

    def get_session(self, robot_id: str, map_id: str):
        return self.stub.GetSession(pb.SessionRef(robot_id=robot_id, map_id=map_id), metadata=self.metadata)

    def reset_session(self, robot_id: str, map_id: str):
        return self.stub.ResetSession(pb.SessionRef(robot_id=robot_id, map_id=map_id), metadata=self.metadata)

    def wait_ready(self, timeout: float = 10.0) -> None:
        grpc.channel_ready_future(self.channel).result(timeout=timeout)

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def split_targets(target) -> list[str]:
    """``"a:1,b:2"`` or ``["a:1", "b:2"]`` -> the addresses; ValueError for none."""
    items = target.split(",") if isinstance(target, str) else list(target)
    targets = [t.strip() for t in items if t and t.strip()]
    if not targets:
        raise ValueError("no gRPC address given")
    return targets
