# A lab in one command: the dashboard, a Dask scheduler and two workers, all from the one image.
#
#   TETHERLAB_TOKEN=$(openssl rand -hex 16) docker compose up --build     # or: podman compose up
#
# The dashboard is at http://localhost:8000/ (control needs ?token=$TETHERLAB_TOKEN once); its
# sweeps run on the cluster (TETHERLAB_DASK_SCHEDULER), as does `tetherlab sweep --scheduler
# tcp://scheduler:8786` run in any of the containers. Every service runs read-only as the image's
# unprivileged user, with a tmpfs /tmp (numba's cache copy, Dask's scratch space), and has a
# health check; the dashboard waits for a healthy scheduler. Flights run on the workers, which
# load the engine compiled at build time as the dashboard does.

x-lab: &lab
  image: localhost/tetherlab:latest
  build: .
  read_only: true
  tmpfs:
    - /tmp
  restart: unless-stopped

services:
  scheduler:
    <<: *lab
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786",
              "--dashboard-address", ":8787"]
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3

  worker-1: &worker
    <<: *lab
    command: ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1",
              "--local-directory", "/tmp", "--dashboard-address", ":8789"]
    depends_on:
      scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3

  worker-2: *worker

  dashboard:
    <<: *lab
    environment:
      TETHERLAB_TOKEN: ${TETHERLAB_TOKEN:?set TETHERLAB_TOKEN, e.g. $(openssl rand -hex 16)}
      TETHERLAB_DASK_SCHEDULER: tcp://scheduler:8786
      TETHERLAB_SWEEP_DIR: /tmp/sweeps
    ports:
      - "${TETHERLAB_PORT:-8000}:8000"
    depends_on:
      scheduler:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"]
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3
