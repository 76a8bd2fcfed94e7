# One image for every part of the swarm: uav-sitl, the radio medium, uav-agent, uav-launch, uav-fault.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /app
COPY pyproject.toml README.md ./
COPY agent ./agent
COPY sitl ./sitl
COPY launcher ./launcher
COPY mavkit ./mavkit
COPY configs ./configs
RUN pip install . \
    && useradd --create-home --uid 10001 --user-group uav \
    && mkdir -p /app/runs && chown uav:uav /app/runs

USER uav
CMD ["uav-launch", "--help"]
