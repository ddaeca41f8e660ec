# syntax=docker/dockerfile:1
# lanet prediction service. Build from the repository root:  docker build -t lanet .
# The build stage runs exactly the build CI runs (.ci/run: `cargo build --release --locked`), so the
# image cannot drift from what is tested. protoc comes from the vendored crate (build.rs); set PROTOC
# to use another.

FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto ./proto
COPY src ./src
# Cache mounts keep the registry and target dir between builds; the binary is copied out of the
# cached target dir in the same step, since the mount is not part of the layer.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked \
    && install -m 0755 target/release/lanet /usr/local/bin/lanet

FROM debian:bookworm-slim AS runtime
# The binary links only glibc, libm and libgcc_s, all in the slim image: no packages to install.
RUN groupadd --system --gid 10001 lanet \
    && useradd --system --uid 10001 --gid lanet --home-dir /app --no-create-home \
       --shell /usr/sbin/nologin lanet
WORKDIR /app
COPY --from=build /usr/local/bin/lanet /usr/local/bin/lanet
# The shipped model. Both files must exist: an image without weights would serve random forecasts.
COPY models/lanet-small/config.json models/lanet-small/model.safetensors ./models/lanet-small/
# LANET_MODEL set explicitly: a model folder given this way must load, or the server refuses to start
# (instead of falling back to random weights as a bare `lanet serve` in a checkout does).
# The binary listens on loopback by default; a container must listen on every interface to be
# reached, so the three listeners are set here: gRPC, /metrics (plain HTTP: publish it only to the
# scraper), and the plaintext health-only listener for probes that can do neither TLS nor tokens.
ENV LANET_MODEL=/app/models/lanet-small \
    LANET_ADDR=0.0.0.0:50051 \
    LANET_METRICS_ADDR=0.0.0.0:9090 \
    LANET_PROBE_ADDR=0.0.0.0:50052 \
    LANET_LOG_FORMAT=json \
    RUST_LOG=info
# TLS and bearer tokens are off until configured (README, "Security"): mount the files read-only and
# name them with LANET_TLS_CERT, LANET_TLS_KEY, LANET_TLS_CLIENT_CA (mutual TLS) and
# LANET_AUTH_TOKEN_FILE, e.g. with -v "$PWD/secrets:/run/secrets/lanet:ro"
# -e LANET_TLS_CERT=/run/secrets/lanet/tls.crt -e LANET_TLS_KEY=/run/secrets/lanet/tls.key
# -e LANET_AUTH_TOKEN_FILE=/run/secrets/lanet/tokens (compose: deploy/compose/docker-compose.secure.yml;
# Kubernetes: Secrets, deploy/k8s/).
USER 10001:10001
EXPOSE 50051 50052 9090
# Model loading takes a few seconds; the server answers NOT_SERVING until ready and while draining.
# The probe listener answers health whether or not TLS and tokens are on.
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["lanet", "health", "--addr", "127.0.0.1:50052", "--timeout", "3s"]
# Exec form: SIGTERM reaches lanet directly, which drains (LANET_DRAIN_TIMEOUT, default 30 s).
ENTRYPOINT ["lanet", "serve"]
