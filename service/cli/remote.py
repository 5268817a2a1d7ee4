"""The client side of ``--grpc`` and ``--http``: the two clients, following a job, uploading a folder."""
from __future__ import annotations


def grpc_client(settings):
    """A :class:`service.client.LocalizationClient` for ``--grpc``: over TLS when ``--tls-ca`` (or a
    client certificate) is given (a bad TLS file is a one-line error: TLSConfigError is a ValueError)."""
    from ..client import LocalizationClient

    return LocalizationClient(settings.grpc, settings.api_key, tls_ca=settings.tls_ca,
                              tls_client_cert=settings.tls_client_cert, tls_client_key=settings.tls_client_key)


def api_client(settings):
    """A :class:`service.http_client.ApiClient` for ``--http``: an https:// URL is verified against
    ``--tls-ca`` (default: the system's roots); TLS flags with an http:// URL are refused."""
    from ..http_client import ApiClient

    return ApiClient(settings.http, settings.api_key, tls_ca=settings.tls_ca,
                     tls_client_cert=settings.tls_client_cert, tls_client_key=settings.tls_client_key)


def dashboard_url(settings, job: dict) -> str:
    """The dashboard page of a job."""
    kind = "evaluations" if job.get("kind") == "evaluate" else "jobs"
    return f"{settings.http.rstrip('/')}/ui/{kind}/{job['id']}"


def follow_job(api, job_id: int, say, poll_s: float = 1.0) -> dict:
    """Poll a job until it ends, showing its progress (a bar on a terminal, throttled lines otherwise)."""
    def show(job: dict) -> None:
        from ..http_client import job_line

        say(job_line(job), job["progress"])

    try:
        return api.wait_job(job_id, on_change=show, poll_s=poll_s)
    finally:
        say.close()


def read_upload(folder: str) -> list[tuple[str, bytes]]:
    """The images of a folder as (name, bytes), in route order, for an upload."""
    from ..vpr.datasets import list_images

    return [(p.name, p.read_bytes()) for p in list_images(folder)]
