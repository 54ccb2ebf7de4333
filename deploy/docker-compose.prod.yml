# Production override: TLS + mTLS, user/password, and the ACL of router-prod.json5.
#
#   SOCNAV_ROUTER_BIND=0.0.0.0 docker compose -f docker-compose.yml -f docker-compose.prod.yml up -d --build
#
# It expects deploy/secrets/ (never commit it; see deploy/README.md, "Production"):
#   secrets/tls/ca.pem, router.pem, router.key    router certificate with SAN DNS:router plus the public
#                                                 host names robots dial
#   secrets/tls/<identity>.pem/.key               one per identity below (CN = identity)
#   secrets/auth/users.txt                        identity:password lines
#   secrets/<identity>.json5                      client-prod.json5 filled in for that identity
# Files read by the socnav containers must be readable by uid 10001, and the router's by the zenohd image's
# user (root in the image).
services:
  router:
    # Endpoints come from router-prod.json5 (tls/0.0.0.0:7447). Keep REST on the compose network and the
    # host's loopback: it bypasses TLS and the ACL.
    command: ["-c", "/etc/zenoh/router.json5", "--rest-http-port", "0.0.0.0:8000"]
    volumes:
      - ./router-prod.json5:/etc/zenoh/router.json5:ro
      - ./secrets/tls:/etc/socnav/tls:ro
      - ./secrets/auth:/etc/socnav/auth:ro

  aggregator:
    command: ["aggregator", "--archive", "/var/lib/socnav/archive", "--zenoh-config", "/etc/socnav/client.json5",
              "--id", "aggregator-1"]
    volumes:
      - ./secrets/aggregator-1.json5:/etc/socnav/client.json5:ro
      - ./secrets/tls/ca.pem:/etc/socnav/tls/ca.pem:ro
      - ./secrets/tls/aggregator-1.pem:/etc/socnav/tls/aggregator-1.pem:ro
      - ./secrets/tls/aggregator-1.key:/etc/socnav/tls/aggregator-1.key:ro

  worker:
    command: ["worker", "--shard", "0/1", "--archive", "/var/lib/socnav/archive", "--zenoh-config",
              "/etc/socnav/client.json5", "--id", "worker-0"]
    volumes:
      - ./secrets/worker-1.json5:/etc/socnav/client.json5:ro
      - ./secrets/tls/ca.pem:/etc/socnav/tls/ca.pem:ro
      - ./secrets/tls/worker-1.pem:/etc/socnav/tls/worker-1.pem:ro
      - ./secrets/tls/worker-1.key:/etc/socnav/tls/worker-1.key:ro

  socnav-exporter:
    command: ["export", "prometheus", "--listen", "0.0.0.0:9464", "--zenoh-config", "/etc/socnav/client.json5",
              "--id", "exporter"]
    volumes:
      - ./secrets/exporter.json5:/etc/socnav/client.json5:ro
      - ./secrets/tls/ca.pem:/etc/socnav/tls/ca.pem:ro
      - ./secrets/tls/exporter.pem:/etc/socnav/tls/exporter.pem:ro
      - ./secrets/tls/exporter.key:/etc/socnav/tls/exporter.key:ro
