# socnav-stream services (aggregator, worker, up, replay, simulate, export ...): `socnav <command>`.
#
#   docker build -f deploy/Dockerfile -t socnav-stream .          (from the repository root)
#   docker run --rm socnav-stream aggregator --archive /var/lib/socnav/archive --connect tcp/router:7447
#
# The Zenoh router is not in this image: use eclipse/zenoh (zenohd), see deploy/docker-compose.yml.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY socnav_stream ./socnav_stream
COPY exporters ./exporters
RUN pip install . && cd / && rm -rf /src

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
