# socnav-stream services (aggregator, worker, up, replay, simulate, export ...): `socnav <command>`.
#
#   docker build -f deploy/Dockerfile -t socnav-stream .          (from the repository root)
#   docker run --rm socnav-stream aggregator --archive /var/lib/socnav/archive --connect tcp/router:7447
#
# The Zenoh router is not in this image: use eclipse/zenoh (zenohd), see deploy/docker-compose.yml.
#
# Two stages: the first has a C compiler and builds the wheel with the compiled trajectory reader
# (socnav_stream/features/_reader.c; without a compiler the package still works, only slower); the
# second installs that wheel and carries no compiler.
FROM python:3.11-slim AS build
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml setup.py README.md ./
COPY socnav_stream ./socnav_stream
COPY exporters ./exporters
RUN pip wheel --no-deps --wheel-dir /wheels . \
    && python -m zipfile -l /wheels/*.whl | grep -q "features/_reader.*\.so"

FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

COPY --from=build /wheels /wheels
RUN pip install /wheels/*.whl && rm -rf /wheels

# An unprivileged user with a fixed uid, so that mounted keys and archives can be given to it
# (chown 10001 on the host).
RUN groupadd --system --gid 10001 socnav \
    && useradd --system --uid 10001 --gid socnav --home-dir /var/lib/socnav --shell /usr/sbin/nologin socnav \
    && mkdir -p /var/lib/socnav/archive /etc/socnav \
    && chown -R socnav:socnav /var/lib/socnav
USER socnav:socnav
WORKDIR /var/lib/socnav

VOLUME ["/var/lib/socnav/archive"]
# `socnav export prometheus --listen 0.0.0.0:9464`
EXPOSE 9464

ENTRYPOINT ["socnav"]
CMD ["--help"]
