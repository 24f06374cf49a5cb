# Tessera render service image: the API (`tessera serve`) and workers (`tessera worker`) share it.
#   docker build -f docker/Dockerfile -t tessera .            (from the repository root)
#   docker compose -f docker/compose.yaml up --scale worker=4  (see compose.yaml)

FROM python:3.11-slim AS build
WORKDIR /src
# only what `pip install .` needs: the packages and their metadata (no tests, no bench data)
COPY pyproject.toml README* ./
COPY renderer ./renderer
COPY service ./service
COPY bench ./bench
# gcc: numba.pycc compiles the renderer's kernels ahead of time into the installed package
# (renderer/aot.py; for x86-64-v2 on x86-64, see renderer.jit.TARGET_CPUS, so the image runs on any
# x86-64 host since about 2009; an older CPU is detected at start and renders on numba's JIT)
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends gcc libc6-dev >/dev/null \
 && python -m venv /opt/tessera \
 && /opt/tessera/bin/pip install --no-cache-dir --upgrade pip \
 && /opt/tessera/bin/pip install --no-cache-dir . \
 && /opt/tessera/bin/python -m renderer.aot build

FROM python:3.11-slim
# runtime only: the virtualenv with Tessera and its runtime dependencies, plus the example scenes and web UI
COPY --from=build /opt/tessera /opt/tessera
COPY scenes /opt/tessera-share/scenes
COPY web /opt/tessera-share/web
RUN useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin tessera \
 && mkdir -p /data/numba-cache \
 && chown -R tessera:tessera /data
ENV PATH=/opt/tessera/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    TESSERA_DATA_DIR=/data \
    TESSERA_EXAMPLES_DIR=/opt/tessera-share/scenes \
    TESSERA_WEB_DIR=/opt/tessera-share/web \
    NUMBA_CACHE_DIR=/data/numba-cache \
    NUMBA_NUM_THREADS=1 \
    OMP_NUM_THREADS=1
USER tessera
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
  CMD ["python", "-c", "import os, sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('TESSERA_PORT', '8000'), timeout=4).status == 200 else 1)"]
ENTRYPOINT ["tessera"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
