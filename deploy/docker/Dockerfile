# syntax=docker/dockerfile:1.7
# sweep: one image for the learner, actors, `sweep serve` and campaigns.
#
#   docker build -f deploy/docker/Dockerfile -t sweep .
#   docker run --rm sweep train --preset paper --episodes 300 --run-dir /data/r1
#   docker run --rm -w /usr/share/sweep sweep campaign deploy/campaigns/smoke.toml --out /data/smoke
#
# The campaign and training files of deploy/ (and the rooms the smoke campaign
# reads) are in /usr/share/sweep, under the paths they have in the repository.
#
# The cache mounts keep the crates.io registry and the target directory
# between builds, so a rebuild after a small change takes seconds, not the
# full ten minutes.

FROM rust:1.95-bookworm AS build
# The commit campaigns record (.git is not in the build context):
#   docker build --build-arg SWEEP_GIT_COMMIT=$(git rev-parse HEAD) …
ARG SWEEP_GIT_COMMIT=unknown
ENV SWEEP_GIT_COMMIT=${SWEEP_GIT_COMMIT}
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked --bin sweep \
    && install -m 0755 target/release/sweep /usr/local/bin/sweep

FROM debian:bookworm-slim
# A fixed, unprivileged user: Kubernetes' runAsNonRoot checks the number.
RUN groupadd --system --gid 10001 sweep \
    && useradd --system --uid 10001 --gid 10001 --home-dir /data --shell /usr/sbin/nologin sweep \
    && mkdir -p /data \
    && chown 10001:10001 /data
COPY --from=build /usr/local/bin/sweep /usr/local/bin/sweep
COPY deploy/docker/learner-entrypoint.sh /usr/local/bin/sweep-learner-entrypoint
COPY deploy/campaigns /usr/share/sweep/deploy/campaigns
COPY deploy/train /usr/share/sweep/deploy/train
COPY shared/testdata/generated /usr/share/sweep/shared/testdata/generated
USER 10001:10001
WORKDIR /data
ENV RUST_LOG=info
EXPOSE 50051 50061
ENTRYPOINT ["/usr/local/bin/sweep"]
CMD ["--help"]
