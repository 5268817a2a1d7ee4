# Two vprloc replicas behind your load balancer, on one PostgreSQL, one Redis and one models store.
#
#   docker compose -f deploy/compose.yaml up -d                    # build the image from ../Dockerfile
#   docker compose -f deploy/compose.yaml run --rm migrate         # once, and after every upgrade
#   docker compose -f deploy/compose.yaml exec replica1 vprloc keys create --scope robot
#   vprloc localize --map office --query run2/ --key $KEY --grpc 127.0.0.1:50051,127.0.0.1:50052
#   docker compose -f deploy/compose.yaml --profile ray up -d      # also a Ray head for training jobs
#
# Every vprloc command here is one the README documents (vprloc migrate / serve / worker / keys);
# every setting is a VPRLOC_<NAME> variable (service/config.py). What is shared, and how:
# - sessions: Redis (VPRLOC_SESSION_STORE). A replica holds a robot's session under a lease that
#   lapses VPRLOC_SESSION_LEASE_MS after its last frame; a robot whose replica dies reconnects to the
#   other (give the client both addresses, or one DNS name) and resumes its sequence.
# - keys, jobs, dashboard sign-ins: PostgreSQL (VPRLOC_DATABASE_URL); any replica serves any operator.
# - the models store: the `models` volume, mounted by every replica and the worker. Versions are
#   immutable directories with checksums, written by a temporary-directory-then-rename, and every
#   replica's version watcher (VPRLOC_VERSION_WATCH_S) swaps a newly trained version in for new sessions
#   while open streams keep theirs. On several hosts the volume must be a shared filesystem (NFS, CephFS,
#   EFS) with atomic rename; docs/design.md ("The models store") says what an object store would need.
# - jobs: run by the `worker` service only (VPRLOC_JOBS_EMBEDDED=0 on the replicas), locally or on Ray.
#
# Plaintext is served on the compose network (VPRLOC_INSECURE=1): put TLS in front, or mount a
# certificate and set VPRLOC_TLS_CERT / VPRLOC_TLS_KEY instead.

x-vprloc: &vprloc
  build: ..
  image: vprloc:latest
  restart: unless-stopped
  volumes:
    - models:/data
  environment: &vprloc-env
    VPRLOC_DATA_DIR: /data
    VPRLOC_DATABASE_URL: postgresql+psycopg://vprloc:vprloc@postgres:5432/vprloc
    VPRLOC_SESSION_STORE: redis://redis:6379/0
    VPRLOC_INSECURE: "1"
    VPRLOC_JOBS_EMBEDDED: "0"
  depends_on:
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy

services:
  postgres:
    image: postgres:16
    restart: unless-stopped
    environment:
      POSTGRES_USER: vprloc
      POSTGRES_PASSWORD: vprloc
      POSTGRES_DB: vprloc
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "vprloc"]
      interval: 5s
      retries: 20

  redis:
    image: redis:7
    restart: unless-stopped
    command: ["redis-server", "--appendonly", "no", "--save", ""]  # sessions are short-lived state
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20

  migrate:
    <<: *vprloc
    restart: "no"
    command: ["vprloc", "migrate"]
    profiles: ["tools"]

  replica1:
    <<: *vprloc
    command: ["vprloc", "serve"]
    ports:
      - "50051:50051"   # gRPC
      - "8001:8000"     # HTTP API and dashboard
    stop_grace_period: 30s  # SIGTERM drains: readiness 503, streams answer what they took, then UNAVAILABLE
    healthcheck:        # readiness: the served maps are loaded and the replica is not draining
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health/ready', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 60s

  replica2:
    <<: *vprloc
    command: ["vprloc", "serve"]
    ports:
      - "50052:50051"
      - "8002:8000"
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/health/ready', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 60s

  worker:
    <<: *vprloc
    command: ["vprloc", "worker"]
    environment:
      <<: *vprloc-env
      # with the `ray` profile up, training jobs go to the Ray head (unset: local worker processes)
      RAY_ADDRESS: ${RAY_ADDRESS:-}

  ray-head:
    <<: *vprloc
    profiles: ["ray"]
    command: ["ray", "start", "--head", "--num-cpus", "8", "--include-dashboard", "false", "--block"]
    # the image needs the `ray` extra for this service: build with pip install -e ".[postgres,ray]"

volumes:
  models:
  postgres:
