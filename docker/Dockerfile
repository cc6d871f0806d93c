# Image for both turbojet processes (plant simulator and ECU); docker-compose.yml
# picks the process with `command:`. Build from the repo root:
#   docker build -f docker/Dockerfile -t turbojet .
# The containers use the host's network namespace to reach the host's vcan0.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /opt/turbojet

# Only what the wheel is built from (keeps .venv/, .git/ and results out of the
# image without relying on a .dockerignore).
COPY pyproject.toml README.md ./
COPY dbc/ dbc/
COPY scenarios/ scenarios/
COPY campaigns/ campaigns/
COPY turbojet_shared/ turbojet_shared/
COPY turbojet/ turbojet/
COPY ecu/ ecu/
COPY plant_sim/ plant_sim/

RUN pip install . \
 && python -c "import turbojet_shared, ecu, plant_sim, turbojet, can, cantools, numpy, scipy"
