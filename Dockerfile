# syntax=docker/dockerfile:1
# The hemirad render service. Build and run (README.md, "Docker"):
#   docker build -t hemirad .
#   docker run --rm -p 8080:8080 hemirad
# Build and runtime use the same Debian release (trixie): a binary linked against a newer glibc
# would not start on an older one.

FROM rust:1.95-slim-trixie AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src/ src/
COPY api/ api/
COPY scenes/ scenes/
# The PostgreSQL schema's migrations, embedded in the binary at build time.
COPY migrations/ migrations/
# Cache mounts keep the registry and the build tree between builds (BuildKit); the binary is
# copied out of the cached target folder because mounts are not part of the image.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin hemirad \
    && cp target/release/hemirad /usr/local/bin/hemirad

FROM debian:trixie-slim AS runtime
LABEL org.opencontainers.image.title="hemirad" \
      org.opencontainers.image.description="Progressive-refinement hemicube radiosity for glTF 2.0 scenes: HTTP render service" \
      org.opencontainers.image.licenses="MIT OR Apache-2.0"
COPY --from=build /usr/local/bin/hemirad /usr/local/bin/hemirad
COPY scenes/ /usr/share/hemirad/scenes/
WORKDIR /usr/share/hemirad
# Inside a container the service must listen on every interface; logs go out as JSON lines.
ENV HEMIRAD_LISTEN=0.0.0.0:8080 \
    HEMIRAD_LOG_FORMAT=json \
    RUST_LOG=info
# No user is created: a numeric, unprivileged uid needs no entry in /etc/passwd, and the service
# writes no files (jobs live in memory, or in the database given by HEMIRAD_DATABASE_URL).
USER 10001:10001
EXPOSE 8080
# The image has no curl: the binary probes itself with a plain socket.
HEALTHCHECK --interval=30s --timeout=3s --start-period=5s --retries=3 \
    CMD ["/usr/local/bin/hemirad", "healthcheck"]
# Exec form, so hemirad is PID 1 and gets SIGTERM; its shutdown budget (8 s) fits in docker stop's 10 s.
# A worker overrides it with ["/usr/local/bin/hemirad", "worker"] (compose.yaml).
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/hemirad", "serve"]
