# syntax=docker/dockerfile:1
# One image for every role of a run (router, coordinator, channel, recorder, vehicles, viewer):
# the role is the `testbed` subcommand compose passes (docker-compose.yml, docs/deploy.md).
#
# Base pin: python:3.11-slim-bookworm, the same tag in both stages (ARG BASE; any Debian 12 image with
# python3 and python3-venv serves too, e.g. one made with debootstrap where Docker Hub is out of
# reach: docs/deploy.md, "Building without Docker Hub"). Only `python3` is called: Debian's own
# Python has no `python` command.
# - 3.11: the oldest Python the package supports (pyproject: requires-python >= 3.11) and the one
#   its tests run on; every binary dependency (numpy, pydantic-core, eclipse-zenoh, rerun-sdk,
#   matplotlib) ships manylinux wheels for it on amd64 and arm64, so nothing is compiled.
# - slim: Debian without compilers or docs (about 45 MB compressed).
# - bookworm: Debian 12 named explicitly, so the OS under the venv never changes release silently
#   (a bare 3.11-slim moves to the next Debian when Docker Hub retags it). The builder and the
#   final stage must share it: the venv's python links to /usr/local/bin/python3.11 of this base.
# - No digest: the tag still receives Debian and CPython security patch releases, which we want
#   in a research testbed that is rebuilt now and then; a digest would freeze them. For a bit-for-bit
#   reproducible image pin one yourself (docs/deploy.md, "Reproducible image").
ARG BASE=python:3.11-slim-bookworm
FROM ${BASE} AS builder

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1

# The build tools live only here: pip, setuptools (our build backend, pyproject's
# build-system.requires >= 77, for the SPDX license string) and wheel, in a venv that the final stage copies as a whole; the
# upper bounds keep a new major release from changing the build unseen. Every dependency comes
# as a wheel, bounded by pyproject.toml; no compiler is needed, and none is installed anywhere.
RUN python3 -m venv /opt/venv \
    && /opt/venv/bin/pip install --no-cache-dir "pip>=24,<27" "setuptools>=77,<90" "wheel>=0.42,<1"

WORKDIR /src
COPY pyproject.toml README.md LICENSE ./
COPY testbed ./testbed
COPY vehicles ./vehicles
COPY channel ./channel
COPY scenarios ./scenarios
# A regular (not editable) install: the final stage needs /opt/venv only, not /src. The checks
# import every role compose starts (a role's --help imports its modules), outside /src.
WORKDIR /
RUN /opt/venv/bin/pip install --no-cache-dir --no-build-isolation /src \
    && /opt/venv/bin/pip uninstall --yes setuptools wheel \
    && rm -rf /src \
    && /opt/venv/bin/testbed --version \
    && for role in router coordinator channel recorder vehicle viewer; do \
         /opt/venv/bin/testbed "$role" --help > /dev/null || exit 1; done \
    && /opt/venv/bin/testbed validate paper-platoon

FROM ${BASE}

LABEL org.opencontainers.image.title="v2x-testbed" \
      org.opencontainers.image.description="Zenoh-based multi-process V2X emulation testbed for CAV platoons" \
      org.opencontainers.image.licenses="Apache-2.0"

ENV PATH="/opt/venv/bin:${PATH}" \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib

# A fixed non-root uid/gid (10001, above any host's login users) that owns /runs: a named volume
# mounted there starts as a copy of this empty, testbed-owned directory, so the processes can write
# their run directories without root.
RUN groupadd --system --gid 10001 testbed \
    && useradd --system --uid 10001 --gid testbed --home-dir /home/testbed --create-home \
       --shell /usr/sbin/nologin testbed \
    && mkdir /runs \
    && chown testbed:testbed /runs

COPY --from=builder /opt/venv /opt/venv

# numeric, so a runtime (or Kubernetes runAsNonRoot) can tell it is not root without /etc/passwd
USER 10001:10001
WORKDIR /home/testbed
# 7447/tcp: Zenoh (the router role listens here); 9090/tcp, 9876/tcp: Rerun web viewer and its gRPC.
EXPOSE 7447 9090 9876

ENTRYPOINT ["testbed"]
CMD ["--help"]
