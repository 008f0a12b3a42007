# urvc with a data volume and a health check. NOT EXERCISED on the development machines
# (no Docker engine there); see README "Hardening and deployment".
#
#   URVC_TOKEN=change-me docker compose -f docker/compose.yaml up -d
services:
  urvc:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: urvc:latest
    ports:
      - "7878:7878"
    environment:
      # Writes need this token; compose refuses to start without one, since the port is open.
      URVC_TOKEN: ${URVC_TOKEN:?set URVC_TOKEN to the write token}
      # Further keys as URVC_<KEY>, e.g. URVC_AUTH_READ: "true", URVC_MAX_QUEUED_WRITES: "64".
    volumes:
      - urvc-data:/data
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:7878/healthz"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3
    # SIGTERM finishes in-flight writes and saves the labels; allow for a large corpus.
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  urvc-data:
