# vprloc server image: the same install as the README (torch first, pinned), runs `vprloc serve`.
# Models store and SQLite database live on the /data volume. Not built in CI (no Docker engine there).
FROM python:3.11-slim

# A CPU build of torch keeps the image small; point TORCH_INDEX_URL at a CPU wheel index to get one
# (an unpinned or default torch pulls a multi-GB CUDA build).
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=""

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    VPRLOC_DATA_DIR=/data VPRLOC_HOST=0.0.0.0 VPRLOC_HTTP_PORT=8000 VPRLOC_GRPC_PORT=50051 \
    VPRLOC_PROCESS_TECHNIQUES=region_drosonet

# Serving the container's 0.0.0.0 in plaintext must be chosen: mount a certificate and set
# VPRLOC_TLS_CERT / VPRLOC_TLS_KEY (and VPRLOC_TLS_CLIENT_CA for mutual TLS), or run with
# -e VPRLOC_INSECURE=1 behind a TLS-terminating proxy or on a private network.
RUN useradd --create-home --uid 10001 vprloc && mkdir /data && chown vprloc /data
WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY service ./service
COPY proto ./proto
COPY migrations ./migrations
RUN pip install --no-cache-dir "torch==${TORCH_VERSION}" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} \
 && pip install --no-cache-dir -e ".[postgres]"

USER vprloc
VOLUME ["/data"]
EXPOSE 8000 50051
# A TCP connect works whether the HTTP port speaks plaintext, TLS or mutual TLS.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s \
  CMD python -c "import socket; socket.create_connection(('127.0.0.1', 8000), timeout=4).close()"
CMD ["vprloc", "serve"]
