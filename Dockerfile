# tetherlab: the live dashboard (FastAPI + viser) in one container; the same image runs a Dask
# scheduler and workers (compose.yaml).
#
#   docker build -t tetherlab .
#   docker run --rm -p 8000:8000 -e TETHERLAB_TOKEN="$(openssl rand -hex 16)" tetherlab
#   docker run --rm -p 8000:8000 --read-only --tmpfs /tmp --user 123456:0 ... tetherlab
#
# The server binds 0.0.0.0 inside the container, so control requests (PATCH /api/params,
# POST /api/control) need the TETHERLAB_TOKEN given at run time; the image holds no token.
#
# It starts warm: the engine is compiled here, at build time, and the entrypoint hands numba a
# writable copy of that cache (scripts/container_entrypoint.sh), as any uid and read-only.
#
# BASE_IMAGE is any Debian-like image with python3 >= 3.11 and its venv module. The default is
# the official slim image; CI builds on a debootstrapped bookworm (scripts/container_check.sh).
ARG BASE_IMAGE=python:3.11-slim

# Stage 1: the runtime requirements ([project] dependencies) read from pyproject.toml. Only this
# list decides whether the dependency layers below are rebuilt, not edits elsewhere in the file
# (tool settings, markers, dev extras).
FROM ${BASE_IMAGE} AS requirements
COPY pyproject.toml /tmp/pyproject.toml
RUN python3 -c "import tomllib; f = open('/tmp/pyproject.toml', 'rb'); print('\n'.join(tomllib.load(f)['project']['dependencies']))" \
        > /tmp/requirements.txt

# Stage 2: the virtualenv, built and slimmed. The one stage with a build tool (binutils' strip);
# only /opt/venv and /opt/tetherlab leave it.
FROM ${BASE_IMAGE} AS build
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_COMPILE=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    NUMBA_CPU_NAME=generic \
    NUMBA_CACHE_DIR=/opt/tetherlab/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends binutils \
    && rm -rf /var/lib/apt/lists/*

# Dependencies before the sources: rebuilt only when the dependency list changes. Versions: the
# newest that pyproject.toml's ranges allow at build time. Installed without bytecode: only the
# modules the warm-up below imports get theirs.
COPY --from=requirements /tmp/requirements.txt /opt/tetherlab/requirements.txt
RUN python3 -m venv /opt/venv \
    && pip install --no-cache-dir -r /opt/tetherlab/requirements.txt

# What the lab never loads: test suites, headers and sources of compiled parts; pyarrow's Flight
# and S3 libraries and its Substrait and ORC modules (the lab reads and writes local Parquet);
# zstandard's cffi backend (it loads the C one); plotly's JupyterLab extension; fontTools'
# optional compiled speed-ups (matplotlib needs fontTools only to write PDF/PS fonts, and its
# pure-Python code does the same); uvloop (the server runs asyncio's own loop, see
# app.server.uvicorn_config); the symbol tables of llvmlite's and pyarrow's libraries (not of
# auditwheel-patched ones: strip breaks those). pyarrow ships its libarrow_python three times
# (wheels have no symlinks): one file, two links.
RUN set -eu; sp=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
    pip uninstall -y -q uvloop; \
    find "$sp" -depth -type d \( -name tests -o -name __pycache__ \) -exec rm -rf {} +; \
    find "$sp" \( -name '*.pyx' -o -name '*.pxd' -o -name '*.pxi' -o -name '*.h' -o -name '*.hpp' -o -name '*.c' -o -name '*.cpp' \) -delete; \
    rm -rf "$sp"/pyarrow/include "$sp"/pyarrow/src "$sp"/pyarrow/*flight* "$sp"/pyarrow/*_s3* \
        "$sp"/pyarrow/_substrait* "$sp"/pyarrow/_pyarrow_cpp_tests* "$sp"/pyarrow/_azurefs* \
        "$sp"/pyarrow/_gcsfs* "$sp"/pyarrow/_hdfs* "$sp"/pyarrow/libarrow_python_parquet_encryption* \
        "$sp"/pyarrow/_parquet_encryption* "$sp"/pyarrow/_dataset_parquet_encryption* \
        "$sp"/pyarrow/_orc* "$sp"/pyarrow/_dataset_orc* "$sp"/zstandard/_cffi* \
        "$sp"/plotly/labextension; \
    find "$sp"/fontTools -name '*.so' -delete; \
    strip --strip-unneeded "$sp"/llvmlite/binding/*.so "$sp"/pyarrow/*.so*; \
    lib="$sp"/pyarrow/libarrow_python; \
    soname=$(objdump -p "$lib.so" | awk '$1 == "SONAME" { print $2 }'); \
    for f in "$lib".so*; do [ "$(basename "$f")" = "$soname" ] || ln -sf "$soname" "$f"; done; \
    python -c "import llvmlite.binding, pyarrow.parquet, pyarrow.dataset, scipy.linalg, pandas, numba, distributed, control, viser, plotly.graph_objects"; \
    find "$sp" -depth -type d -name __pycache__ -exec rm -rf {} +

# The project, installed editable from /opt/tetherlab: the app finds its static files at
# Path(app.__file__).parent.parent / "static", which holds only while the packages are imported
# from the source tree. Then the warm-up, as the server and the workers use the engine: numba
# compiles the PlackettRLS update, the estimator rows and the batch kernel into NUMBA_CACHE_DIR
# (generic x86-64 code, NUMBA_CPU_NAME, so the cache fits any machine that runs the image), and
# Python writes the bytecode of every module those imports reach.
COPY pyproject.toml README.md /opt/tetherlab/
COPY sim_core/ /opt/tetherlab/sim_core/
COPY app/ /opt/tetherlab/app/
COPY static/ /opt/tetherlab/static/
COPY scripts/container_entrypoint.sh /usr/local/bin/tetherlab-entrypoint
RUN pip install --no-cache-dir --no-deps --editable /opt/tetherlab \
    && pip uninstall -y -q pip setuptools wheel \
    && python -m compileall -q /opt/tetherlab/sim_core /opt/tetherlab/app \
    && python -c "from app.server import prepare_engine; prepare_engine()" \
    && python -c "from sim_core import Simulation, scenarios; from sim_core.params import apply_changes; from sim_core.batch import fly_metrics; [Simulation(apply_changes(scenarios.get('paper'), {'estimator': e})).run(3) for e in ('forgetting', 'window')]; fly_metrics([scenarios.get('paper')], [0], 0.1)" \
    && python -c "import app.cli, app.main, app.sweeps, app.report, app.view3d, app.figures, sim_core.sweep, distributed, distributed.cli.dask_scheduler, distributed.cli.dask_worker, pyarrow.parquet, pyarrow.dataset, control, plotly.graph_objects, plotly.io, uvicorn.protocols.http.httptools_impl, uvicorn.protocols.websockets.websockets_sansio_impl; app.main.create_app()" \
    && python -c "import pathlib, app; s = pathlib.Path(app.__file__).resolve().parent.parent / 'static'; assert (s / 'index.html').is_file(), s" \
    && tetherlab --help > /dev/null \
    && chmod -R a+rX /opt/tetherlab /opt/venv \
    && chmod 0755 /usr/local/bin/tetherlab-entrypoint \
    && rm -rf /tmp/matplotlib

# Stage 3: the runtime file system: the base without documentation, translations or apt lists,
# and the unprivileged user (fixed uid/gid 10001, so volume permissions and Kubernetes'
# runAsNonRoot can rely on the number; its home, the working directory, is the one place it can
# write unless the container is read-only). An arbitrary uid (group 0) runs the image as well:
# it writes only to /tmp.
FROM ${BASE_IMAGE} AS runtime
RUN groupadd --system --gid 10001 --key SYS_GID_MAX=10001 tetherlab \
    && useradd --system --uid 10001 --gid tetherlab --create-home --home-dir /home/tetherlab \
        --shell /usr/sbin/nologin --key SYS_UID_MAX=10001 tetherlab \
    && rm -rf /usr/share/doc /usr/share/man /usr/share/info /usr/share/locale /usr/share/lintian \
        /var/lib/apt/lists/* /var/cache/apt/* /var/cache/debconf/*-old /var/log/*

# Stage 4: the image, one layer for the system and one for the lab.
FROM scratch
# The trimmed system as one layer: deleting files in a layer above the base would not shrink it.
# hadolint ignore=DL3067
COPY --from=runtime / /
COPY --from=build /opt/venv /opt/venv
COPY --from=build /opt/tetherlab /opt/tetherlab
COPY --from=build /usr/local/bin/tetherlab-entrypoint /usr/local/bin/tetherlab-entrypoint

LABEL org.opencontainers.image.title="tetherlab" \
      org.opencontainers.image.description="Tethered quad-rotor simulation, identification and adaptive control dashboard" \
      org.opencontainers.image.licenses="MIT"

ENV LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    NUMBA_CPU_NAME=generic \
    MPLCONFIGDIR=/tmp/matplotlib \
    DASK_TEMPORARY_DIRECTORY=/tmp \
    TETHERLAB_HOST=0.0.0.0 \
    TETHERLAB_PORT=8000

WORKDIR /home/tetherlab
USER 10001:10001

EXPOSE 8000

# Slim images have no curl: ask /api/health with the standard library. TETHERLAB_PORT names the
# port the server listens on (keep it in step with --port when overriding the command).
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/api/health' % os.environ.get('TETHERLAB_PORT', '8000'), timeout=4)"]

ENTRYPOINT ["/usr/local/bin/tetherlab-entrypoint"]
CMD ["tetherlab", "serve", "--host", "0.0.0.0", "--port", "8000"]
