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

# What the lab never loads (its import paths traced: the server, the control view, sweeps on a
# cluster, reports, the 3D view, a Dask worker): test suites, type stubs, headers and sources of
# compiled parts; pyarrow's Flight, S3 and ORC modules (local Parquet only; every pyarrow module
# links libarrow_substrait, so that library stays); scipy's io, odr, cluster, datasets, misc and
# fftpack, and stats' UNU.RAN samplers; numpy's distutils and SIMD test module; numba's CUDA
# target; Pillow's AVIF, WebP, colour-management, FreeType and math modules with the libraries
# only they link (each plugin checks for its module; matplotlib draws text with its own
# FreeType); matplotlib's fonts other than its default DejaVu Sans and its last-resort glyphs,
# its sample data and Tk backend; plotly's JupyterLab extension, FigureWidget and its bundle
# (they need anywidget);
# dask's dataframe (it needs pandas, which the image goes without); pygments (rich highlights
# code with it; the lab never asks) and tzdata (Python and dateutil read the system's zoneinfo);
# trimesh and imageio (viser loads them only for meshes from files, images and renders, which
# the 3D view does not use); plotly's JupyterLab extension in share/;
# the TypeScript sources of viser's client (it serves the built one); zstandard's cffi backend
# (it loads the C one); fontTools' optional compiled speed-ups (matplotlib needs fontTools only
# to write PDF/PS fonts, and its pure-Python code does the same); uvloop (the server runs
# asyncio's own loop, see app.server.uvicorn_config); the symbol tables of every compiled module
# and library, except the auditwheel-vendored ones in *.libs (strip breaks their patched
# layout). pyarrow ships its libarrow_python three times and scipy the gfortran runtime numpy
# also vendors (wheels have no symlinks): one file, links for the rest.
RUN set -eu; sp=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
    pip uninstall -y -q uvloop pygments tzdata trimesh imageio; \
    rm -rf /opt/venv/share; \
    find "$sp" -depth -type d \( -name tests -o -name test -o -name __pycache__ \) -exec rm -rf {} +; \
    find "$sp" \( -name '*.pyx' -o -name '*.pxd' -o -name '*.pxi' -o -name '*.pyi' -o -name '*.h' -o -name '*.hpp' -o -name '*.c' -o -name '*.cpp' \) -delete; \
    rm -rf "$sp"/pyarrow/include "$sp"/pyarrow/src "$sp"/pyarrow/*flight* "$sp"/pyarrow/*_s3* \
        "$sp"/pyarrow/_substrait* "$sp"/pyarrow/_pyarrow_cpp_tests* "$sp"/pyarrow/_azurefs* \
        "$sp"/pyarrow/_gcsfs* "$sp"/pyarrow/_hdfs* "$sp"/pyarrow/libarrow_python_parquet_encryption* \
        "$sp"/pyarrow/_parquet_encryption* "$sp"/pyarrow/_dataset_parquet_encryption* \
        "$sp"/pyarrow/_orc* "$sp"/pyarrow/_dataset_orc* "$sp"/zstandard/_cffi* \
        "$sp"/scipy/io "$sp"/scipy/odr "$sp"/scipy/cluster "$sp"/scipy/datasets "$sp"/scipy/misc \
        "$sp"/scipy/fftpack "$sp"/numpy/distutils "$sp"/PIL/_avif* \
        "$sp"/pillow.libs/libavif* "$sp"/plotly/labextension "$sp"/plotly/package_data/widgetbundle.js \
        "$sp"/viser/client/src "$sp"/viser/client/package-lock.json "$sp"/scipy/stats/_unuran \
        "$sp"/numpy/_core/_simd.* "$sp"/numpy/_core/_multiarray_tests.* "$sp"/numba/cuda \
        "$sp"/PIL/_webp.* "$sp"/PIL/_imagingcms.* "$sp"/PIL/_imagingft.* "$sp"/PIL/_imagingmath.* \
        "$sp"/pillow.libs/libwebp* "$sp"/pillow.libs/libsharpyuv* "$sp"/pillow.libs/liblcms2* \
        "$sp"/pillow.libs/libfreetype* "$sp"/pillow.libs/libharfbuzz* "$sp"/pillow.libs/libpng16* \
        "$sp"/pillow.libs/libbrotli* "$sp"/matplotlib/mpl-data/sample_data \
        "$sp"/matplotlib/backends/_tkagg.* \
        "$sp"/plotly/graph_objs/_figurewidget.py "$sp"/plotly/basewidget.py "$sp"/dask/dataframe; \
    find "$sp"/matplotlib/mpl-data/fonts -type f -not -name 'DejaVuSans*' -not -name 'LastResort*' -delete; \
    find "$sp"/fontTools -name '*.so' -delete; \
    find "$sp" -type f \( -name '*.so' -o -name '*.so.*' \) -not -path '*.libs/*' \
        -exec strip --strip-unneeded {} +; \
    lib="$sp"/pyarrow/libarrow_python; \
    soname=$(objdump -p "$lib.so" | awk '$1 == "SONAME" { print $2 }'); \
    for f in "$lib".so*; do [ "$(basename "$f")" = "$soname" ] || ln -sf "$soname" "$f"; done; \
    for f in "$sp"/scipy.libs/*; do \
        twin="$sp/numpy.libs/$(basename "$f")"; \
        if [ -f "$twin" ] && cmp -s "$f" "$twin"; then ln -sf "../numpy.libs/$(basename "$f")" "$f"; fi; \
    done; \
    python -c "import llvmlite.binding, pyarrow.parquet, pyarrow.dataset, scipy.linalg, numba, distributed, viser, plotly.graph_objects, PIL.Image, zstandard, yaml, msgpack, io, control as ct; import matplotlib.pyplot as plt; ct.step_response(ct.feedback(ct.tf([1.0], [1.0, -1.8, 0.81], 0.02), 1)); plt.plot([0, 1]); plt.title('x'); b = io.BytesIO(); plt.savefig(b, format='png'); b.seek(0); PIL.Image.open(b).load()"; \
    find "$sp" -depth -type d -name __pycache__ -exec rm -rf {} +

# The project, installed editable from /opt/tetherlab: the app finds its static files at
# Path(app.__file__).parent.parent / "static", which holds only while the packages are imported
# from the source tree. pip leaves the image, and with it the install records (RECORD: only pip
# reads them). Then the warm-up, as the server and the workers use the engine: numba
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
    && rm -f /opt/venv/lib/python3.11/site-packages/*.dist-info/RECORD \
    && python -m compileall -q /opt/tetherlab/sim_core /opt/tetherlab/app \
    && python -c "from app.server import prepare_engine; prepare_engine()" \
    && python -c "from sim_core import Simulation, scenarios; from sim_core.params import apply_changes; from sim_core.batch import fly_metrics; [Simulation(apply_changes(scenarios.get('paper'), {'estimator': e})).run(3) for e in ('forgetting', 'window')]; fly_metrics([scenarios.get('paper')], [0], 0.1)" \
    && python -c "import app.cli, app.main, app.sweeps, app.report, app.view3d, app.figures, sim_core.sweep, distributed, distributed.cli.dask_scheduler, distributed.cli.dask_worker, pyarrow.parquet, pyarrow.dataset, control, plotly.graph_objects, plotly.io, uvicorn.protocols.http.httptools_impl, uvicorn.protocols.websockets.websockets_sansio_impl; app.main.create_app()" \
    && python -c "import pathlib, app; s = pathlib.Path(app.__file__).resolve().parent.parent / 'static'; assert (s / 'index.html').is_file(), s" \
    && tetherlab --help > /dev/null \
    && chmod -R a+rX /opt/tetherlab /opt/venv \
    && chmod 0755 /usr/local/bin/tetherlab-entrypoint \
    && rm -rf /tmp/matplotlib

# Stage 3: the runtime file system: the unprivileged user (fixed uid/gid 10001, so volume
# permissions and Kubernetes' runAsNonRoot can rely on the number; its home, the working
# directory, is the one place it can write unless the container is read-only; an arbitrary uid
# (group 0) runs the image as well and writes only to /tmp), then the base without
# documentation, translations, apt's lists and the packages nothing in the image runs once the
# user exists: apt and its TLS and crypto libraries, perl and debconf (the maintainer scripts'
# tools), the account tools, e2fsprogs, util-linux, diffutils and the openssl command
# (Python links libssl itself); venv's wheels, distutils and lib2to3; Berkeley DB, Kerberos
# and NIS, with the dbm.ndbm and nis modules that alone link them (dbm falls back to dbm.dumb);
# the standard library's own tests, help topics and test modules; glibc's iconv modules
# (Python's codecs are its own); the leap-second time zones. dpkg's status stays accurate, so scanners see what is installed.
FROM ${BASE_IMAGE} AS runtime
RUN groupadd --system --gid 10001 --key SYS_GID_MAX=10001 tetherlab \
    && useradd --system --uid 10001 --gid tetherlab --create-home --home-dir /home/tetherlab \
        --shell /usr/sbin/nologin --key SYS_UID_MAX=10001 tetherlab \
    && dpkg --purge --force-remove-essential --force-depends \
        apt libapt-pkg6.0 gpgv debian-archive-keyring libgnutls30 libp11-kit0 libidn2-0 \
        libunistring2 libtasn1-6 libnettle8 libhogweed6 libseccomp2 libxxhash0 libsystemd0 \
        libgcrypt20 libgpg-error0 liblz4-1 libudev1 e2fsprogs libss2 libext2fs2 login passwd \
        libsemanage2 libsepol2 libsemanage-common util-linux bsdutils util-linux-extra diffutils \
        python3-venv python3.11-venv python3-pip-whl python3-setuptools-whl python3-distutils \
        python3-lib2to3 openssl libdb5.3 libnsl2 libtirpc3 libtirpc-common libgssapi-krb5-2 \
        libkrb5-3 libk5crypto3 libkrb5support0 libkeyutils1 perl-base debconf >/dev/null 2>&1 \
    && stdlib=$(python3 -c "import sysconfig; print(sysconfig.get_paths()['stdlib'])") \
    && rm -rf "$stdlib"/test "$stdlib"/pydoc_data "$stdlib"/ensurepip "$stdlib"/idlelib \
        "$stdlib"/lib-dynload/_test* "$stdlib"/lib-dynload/_ctypes_test* "$stdlib"/lib-dynload/xx* \
        "$stdlib"/lib-dynload/_xx* "$stdlib"/lib-dynload/nis.* "$stdlib"/lib-dynload/_dbm.* \
    && rm -rf /usr/share/doc /usr/share/man /usr/share/info /usr/share/locale /usr/share/lintian \
        /usr/lib/x86_64-linux-gnu/gconv /usr/share/zoneinfo/right /var/lib/apt /var/cache/apt /var/cache/debconf \
        /var/lib/dpkg/*-old /var/log/* \
    && python3 -c "import ssl, hashlib, sqlite3, ctypes, lzma, bz2, zoneinfo, uuid; zoneinfo.ZoneInfo('UTC')"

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
