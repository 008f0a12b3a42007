# urvc service image. NOT EXERCISED on the development machines (no Docker engine there):
# every step runs what README "Hardening and deployment" runs by hand.
#
#   docker build -f docker/Dockerfile -t urvc .        # from the repository root
#   docker run -p 7878:7878 -e URVC_TOKEN=change-me -v urvc-data:/data urvc

# 1. Build: the README's `cargo build --release`, with the committed Cargo.lock.
#    FFmpeg's development libraries and libclang: ffmpeg-next binds Debian's FFmpeg (LeRobot
#    videos) and generates its bindings at build time.
FROM rust:1-bookworm AS build
RUN apt-get update \
 && apt-get install -y --no-install-recommends pkg-config libclang-dev \
      libavcodec-dev libavformat-dev libavutil-dev libswscale-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin urvc

# 2. ONNX Runtime from its PyPI wheel (urvc loads it at run time; ort never downloads it):
#    the README's `pip download onnxruntime==1.32.0 --no-deps --only-binary=:all:`.
FROM python:3.11-slim-bookworm AS ort
RUN pip download --no-cache-dir onnxruntime==1.32.0 --no-deps --only-binary=:all: -d /wheel \
 && python -m zipfile -e /wheel/onnxruntime-*.whl /wheel/x \
 && cp /wheel/x/onnxruntime/capi/libonnxruntime.so.1.32.0 /libonnxruntime.so.1.32.0

# 3. Runtime: Debian slim with FFmpeg's shared libraries, a non-root user, the data
#    directory as a volume.
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates curl \
      libavcodec59 libavformat59 libavutil57 libswscale6 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin urvc \
 && mkdir -p /data /etc/urvc \
 && chown urvc:urvc /data
COPY --from=build /src/target/release/urvc /usr/local/bin/urvc
COPY --from=ort /libonnxruntime.so.1.32.0 /opt/onnxruntime/libonnxruntime.so.1.32.0
COPY config/urvc.toml /etc/urvc/urvc.toml
ENV ORT_DYLIB_PATH=/opt/onnxruntime/libonnxruntime.so.1.32.0 \
    RUST_LOG=info
USER urvc
VOLUME ["/data"]
EXPOSE 7878
# /healthz never needs the token (also with server.auth_read).
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS http://127.0.0.1:7878/healthz >/dev/null || exit 1
# SIGTERM (docker stop) finishes in-flight writes and exits 0; give it time.
STOPSIGNAL SIGTERM
ENTRYPOINT ["urvc"]
# The README's `urvc serve --config config/urvc.toml --data-dir …`, listening on all
# interfaces of the container. Set URVC_TOKEN: the port is reachable from outside.
CMD ["serve", "--config", "/etc/urvc/urvc.toml", "--data-dir", "/data", "--listen", "0.0.0.0:7878"]
