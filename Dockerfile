# One image for every part of the swarm: uav-sitl, the radio medium, uav-agent, uav-launch,
# uav-fault, uav-health. docs/launcher.md (Docker, Podman) says how to build it.
#
#   docker build -t uav-swarm .                                  # from the package index
#   docker build --build-arg EXTRAS=plots -t uav-swarm:plots .   # with matplotlib, for uav-report
#   docker build --build-arg BASE=<a local python image> --build-arg PIP_NO_INDEX=1 -t uav-swarm .
#                                      # air-gapped: the wheels in ./wheelhouse (docs/launcher.md)
#
# BASE is any image with python3 (3.11 or newer) and its venv module. PIP_NO_INDEX=1 installs
# from ./wheelhouse only (pip's own variable, read by every pip call below). RUN --mount needs
# BuildKit (Docker's default builder since 23.0) or Podman/Buildah.
ARG BASE=python:3.11-slim
FROM ${BASE}

ARG EXTRAS=""
ARG PIP_NO_INDEX=0
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_FIND_LINKS=/wheelhouse \
    MPLBACKEND=Agg \
    PATH=/opt/venv/bin:$PATH

# The dependency layer: only pyproject.toml and the wheelhouse go in, so a change of the code
# reuses it. The requirements are the project's own (plus EXTRAS' and the build backend),
# read from pyproject.toml rather than written down twice. The wheelhouse is mounted for the
# install, not copied: its wheels would stay in a layer of the image.
WORKDIR /src
COPY pyproject.toml README.md ./
RUN --mount=type=bind,source=wheelhouse,target=/wheelhouse \
    python3 -m venv /opt/venv \
    && python3 -c "import sys, tomllib; p = tomllib.load(open('pyproject.toml', 'rb')); \
extras = [e for e in sys.argv[1].split(',') if e]; \
reqs = p['build-system']['requires'] + p['project']['dependencies'] + [r for e in extras for r in p['project']['optional-dependencies'][e]]; \
open('/tmp/requirements.txt', 'w').write('\n'.join(reqs) + '\n')" "$EXTRAS" \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

COPY agent ./agent
COPY sitl ./sitl
COPY launcher ./launcher
COPY mavkit ./mavkit
COPY configs ./configs
RUN pip install --no-deps --no-build-isolation . \
    && mkdir -p /app/runs \
    && cp -r configs /app/configs \
    && rm -rf /src \
    && useradd --create-home --uid 10001 --user-group uav \
    && chown 10001:10001 /app/runs

WORKDIR /app
USER 10001:10001
# uav-health asks a status or control socket for a reply: by default the agent's status
# socket as docker-compose.yml binds it; the sitl's and the medium's services name their own.
HEALTHCHECK --interval=10s --timeout=5s --start-period=20s --retries=3 CMD ["uav-health", "udp:127.0.0.1:47001"]
CMD ["uav-launch", "--help"]
