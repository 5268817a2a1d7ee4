"""The HTTP API (FastAPI), served by the same process as gRPC."""
from .app import create_app

__all__ = ["create_app"]
