# syntax=docker/dockerfile:1
# The Skybridge image: every `skybridge` command, run as an unprivileged user. Built from the
# repository root (docker/compose.yaml does it): docker build -f docker/Dockerfile .
FROM python:3.11-slim

# The user the services run as. Files mounted from the host (runs/, the Zenoh configs, the
# MAVLink key) must be readable, and runs/ writable, by this uid: build with your own
# (docker compose build, with SKYBRIDGE_UID=$(id -u) SKYBRIDGE_GID=$(id -g)).
ARG UID=1000
ARG GID=1000

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

# The CPU build of PyTorch goes in first, pinned as in the Makefile: an unpinned torch would
# pull a CUDA build of several GB.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /app

# The dependencies next, from pyproject.toml alone, so that a change to the code rebuilds
# only the last layers.
COPY pyproject.toml README.md ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
        > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

# The project itself; the shipped policies stay in /app/agent/policies for `--policy`.
COPY sim ./sim
COPY bridge ./bridge
COPY agent ./agent
COPY recordings ./recordings
COPY skybridge ./skybridge
RUN pip install --no-deps . \
    && groupadd --gid "${GID}" skybridge \
    && useradd --uid "${UID}" --gid "${GID}" --create-home --shell /usr/sbin/nologin skybridge

USER skybridge

# A compose service's `command:` is the whole command line, exactly as run locally.
ENTRYPOINT []
CMD ["skybridge", "--help"]
