"""A small client of the HTTP API (httpx), used by ``vprloc map create/train --http``, ``vprloc eval --http``
and ``vprloc keys ... --http``."""
from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import httpx

#: Terminal job states.
FINISHED = ("succeeded", "failed", "cancelled")


class ApiError(Exception):
    """The API answered with an error status; the message is the server's ``detail``."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def zip_images(images: Sequence[tuple[str, bytes]]) -> bytes:
    """A stored (uncompressed) zip of ``(filename, bytes)``: one part instead of thousands."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, data in images:
            archive.writestr(name, data)
    return buffer.getvalue()


def stage_text(stage: str | None, message: str | None) -> str:
    """A job's stage and message as one phrase: "fit:hog: 3/40 references", "done" (not "done: done"),
    "" when it has neither (a queued job)."""
    parts = [p for p in (stage, message) if p and p != "-"]
    if len(parts) == 2 and parts[0] == parts[1]:
        parts = parts[:1]
    return ": ".join(parts)


def job_line(job: Mapping[str, Any]) -> str:
    """One progress line of a job: "job 3 queued", "job 3 running 40%: fit:hog: epoch 4/10"."""
    what = stage_text(job.get("stage"), job.get("message"))
    done = f" {job['progress']:.0%}" if job.get("status") != "queued" else ""
    return f"job {job['id']} {job['status']}{done}" + (f": {what}" if what else "")


class ApiClient:
    """``ApiClient("http://host:8000", key)``; every method raises :class:`ApiError` on a 4xx/5xx.

    An ``https://`` URL is verified (certificate chain and host name) against ``tls_ca`` when given,
    else against httpx's default roots; ``tls_client_cert`` / ``tls_client_key`` present a client
    certificate to a server that requires one (mutual TLS). Each is a PEM file path or PEM bytes.
    TLS settings with an ``http://`` URL are refused: they would silently not apply.
    """

    def __init__(self, base_url: str, key: str | None, timeout: float = 600.0, *, tls_ca=None,
                 tls_client_cert=None, tls_client_key=None) -> None:
        from .tls import TLSConfigError, load_client_tls

        material = load_client_tls(tls_ca, tls_client_cert, tls_client_key)
        https = base_url.lower().startswith("https://")
        if material is not None and not https:
            raise TLSConfigError(f"TLS settings (--tls-ca, --tls-client-cert) need an https:// URL, got {base_url}")
        verify = material.ssl_context() if material is not None else True  # True: httpx's default roots
        headers = {"authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout, verify=verify)

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check(self, response: httpx.Response) -> httpx.Response:
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail")
            except (ValueError, AttributeError):
                detail = response.text
            raise ApiError(response.status_code, detail if isinstance(detail, str) else json.dumps(detail))
        return response

    # -- maps ----------------------------------------------------------------------------------
    def create_map(self, name: str, images: Sequence[tuple[str, bytes]] | None = None,
                   place_names: Sequence[str] | None = None, description: str = "", extends: int | None = None,
                   *, poses_csv: tuple[str, bytes] | None = None, recording: Sequence[tuple[str, bytes]] | None = None,
                   image_topic: str | None = None, pose_topic: str | None = None,
                   every: str | None = None) -> dict[str, Any]:
        """Upload a reference traversal as a new version of map ``name`` (with ``extends``: the places
        of that ready version followed by these); returns the version. The traversal is ``images``
        (with ``poses_csv``: ``(filename, bytes)`` of a CSV of one pose per image) or a ``recording``
        (its file, or a ROS 2 bag folder's files) read on the server from ``image_topic`` (and
        ``pose_topic``, subsampled ``every``)."""
        data = {"description": description}
        if extends is not None:
            data["extends"] = str(int(extends))
        if place_names is not None:
            data["place_names"] = json.dumps(list(place_names))
        files: list[tuple[str, tuple[str, bytes, str]]] = []
        if recording is not None:
            data.update({k: v for k, v in (("image_topic", image_topic), ("pose_topic", pose_topic),
                                           ("every", every)) if v})
            files += [("recording", (part_name, part, "application/octet-stream")) for part_name, part in recording]
        else:
            files.append(("archive", ("references.zip", zip_images(images or []), "application/zip")))
            if poses_csv is not None:
                files.append(("poses", (poses_csv[0], poses_csv[1], "text/csv")))
        return self._check(self.http.post(f"/api/v1/maps/{name}/versions", data=data, files=files)).json()

    def get_map(self, name: str) -> dict[str, Any]:
        return self._check(self.http.get(f"/api/v1/maps/{name}")).json()

    def list_maps(self) -> list[dict[str, Any]]:
        return self._check(self.http.get("/api/v1/maps")).json()["maps"]

    def delete_map(self, name: str) -> None:
        """Delete a map and all its versions (409 with the reason while one is in use)."""
        self._check(self.http.delete(f"/api/v1/maps/{name}"))

    def delete_version(self, name: str, version: int) -> None:
        self._check(self.http.delete(f"/api/v1/maps/{name}/versions/{version}"))

    # -- jobs ----------------------------------------------------------------------------------
    def train_map(self, name: str, version: int | None, techniques: Sequence[str],
                  params: Mapping[str, Mapping[str, Any]] | None = None, seed: int = 0) -> dict[str, Any]:
        """Queue a training job for the version (default: the newest); returns the job."""
        body = {"map": name, "version": version, "techniques": list(techniques), "params": dict(params or {}),
                "seed": seed}
        return self._check(self.http.post("/api/v1/jobs/train", json=body)).json()

    def job(self, job_id: int) -> dict[str, Any]:
        return self._check(self.http.get(f"/api/v1/jobs/{job_id}")).json()

    def list_jobs(self, kind: str | None = None, status: str | None = None, map_name: str | None = None,
                  limit: int = 50) -> list[dict[str, Any]]:
        query = {k: v for k, v in (("kind", kind), ("status", status), ("map", map_name), ("limit", limit)) if v}
        return self._check(self.http.get("/api/v1/jobs", params=query)).json()["jobs"]

    def delete_job(self, job_id: int) -> None:
        """Delete a finished job (an evaluation with its results); 409 while it is queued or running."""
        self._check(self.http.delete(f"/api/v1/jobs/{job_id}"))

    def cancel_job(self, job_id: int) -> dict[str, Any]:
        return self._check(self.http.post(f"/api/v1/jobs/{job_id}/cancel")).json()

    def wait_job(self, job_id: int, progress: Callable[[str], None] | None = None, poll_s: float = 1.0,
                 timeout_s: float | None = None, on_change: Callable[[dict[str, Any]], None] | None = None
                 ) -> dict[str, Any]:
        """Poll until the job ends; ``progress`` gets a line and ``on_change`` the job whenever stage,
        message or progress change."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        last = None
        while True:
            job = self.job(job_id)
            seen = (job["status"], job["stage"], job["message"], round(job["progress"], 2))
            if on_change is not None and seen != last:
                on_change(job)
            if progress is not None and seen != last:
                progress(job_line(job))
            last = seen
            if job["status"] in FINISHED:
                return job
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout_s} s")
            time.sleep(poll_s)

    # -- evaluations ---------------------------------------------------------------------------
    def evaluate(self, map_name: str, methods: Sequence[str], queries: Sequence[tuple[str, bytes]] | None = None,
                 *, query_path: str | Path | None = None, version: int | None = None, tolerance: int | None = None,
                 ground_truth: Mapping[str, Any] | None = None, seed: int = 0,
                 technique_params: Mapping[str, Mapping[str, Any]] | None = None,
                 recording: Sequence[tuple[str, bytes]] | None = None, image_topic: str | None = None,
                 pose_topic: str | None = None, every: str | None = None,
                 ground_truth_radius_m: float | None = None) -> dict[str, Any]:
        """Queue an evaluation of ``methods`` against a map version; returns ``{"job": ..., ...}``.

        Give the queries as ``(filename, bytes)`` (sent as one zip) or, with an admin key, as a
        server-side ``query_path``, or as a ``recording`` (its file or a ROS 2 bag folder's files) read
        from ``image_topic`` (``pose_topic``: the queries' poses, for the position error); the ground
        truth as a ``tolerance``, a ``ground_truth`` dict or, with poses, ``ground_truth_radius_m``.
        """
        data: dict[str, Any] = {"map": map_name, "methods": ",".join(methods), "seed": str(seed)}
        if version is not None:
            data["version"] = str(version)
        if tolerance is not None:
            data["tolerance"] = str(tolerance)
        if technique_params:
            data["technique_params"] = json.dumps(technique_params)
        if query_path is not None:
            data["query_path"] = str(query_path)
        data.update({k: str(v) for k, v in (("image_topic", image_topic), ("pose_topic", pose_topic),
                                            ("every", every), ("ground_truth_radius_m", ground_truth_radius_m))
                     if v is not None})
        files: list[tuple[str, tuple[str, bytes, str]]] = []
        if queries is not None:
            files.append(("archive", ("queries.zip", zip_images(queries), "application/zip")))
        for part_name, part in recording or ():
            files.append(("recording", (part_name, part, "application/octet-stream")))
        if ground_truth is not None:
            files.append(("ground_truth", ("ground_truth.json", json.dumps(ground_truth).encode(), "application/json")))
        return self._check(self.http.post("/api/v1/evaluations", data=data, files=files or None)).json()

    def evaluation(self, job_id: int) -> dict[str, Any]:
        return self._check(self.http.get(f"/api/v1/evaluations/{job_id}")).json()

    def download(self, url: str, path: str | Path) -> Path:
        """Save a plot (or any file the API links to) to ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(self._check(self.http.get(url)).content)
        return path

    # -- API keys (admin) ----------------------------------------------------------------------
    def list_keys(self) -> list[dict[str, Any]]:
        """Every key's prefix, scope, name and times (never the key)."""
        return self._check(self.http.get("/api/v1/keys")).json()["keys"]

    def create_key(self, scope: str, name: str) -> dict[str, Any]:
        """A new key; the answer's ``key`` is the key itself, shown this once."""
        return self._check(self.http.post("/api/v1/keys", json={"scope": scope, "name": name})).json()

    def revoke_key(self, prefix: str) -> dict[str, Any]:
        """Revoke the key with this prefix; ``revoked_now`` is False if it already was."""
        return self._check(self.http.post(f"/api/v1/keys/{prefix}/revoke")).json()
