# One image for every process of the cluster: learner, replay, model-trainer, actor,
# policy-server, the grpc-health probe the health checks run, and table1 (one run of a grid
# per container: swarm/grid.yml, k8s/grid). It holds binaries built on the host
# (deploy/build-images.sh stages them, with the MuJoCo library and the model files, into the
# build context), so building the image compiles nothing and needs no network.
#
# BASE is any Debian bookworm (or compatible glibc >= 2.36) root: by default the one
# build-images.sh makes with debootstrap from Debian's package archive (no registry needed);
# `--build-arg BASE=debian:bookworm-slim` uses the public image instead.
ARG BASE=mscv-base:bookworm
FROM ${BASE}

COPY lib/ /usr/local/lib/
COPY bin/ /usr/local/bin/
COPY assets/ /usr/local/share/mscv/assets/

# One UID for every container: iceoryx2's shared-memory segments and files are created with
# the creator's owner and mode, and the other processes of the run must be able to open them.
# The mount points exist in the image, owned by that user, so that new named volumes start
# with that owner.
RUN ldconfig \
    && groupadd --gid 10001 mscv \
    && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /var/lib/mscv --shell /usr/sbin/nologin mscv \
    && mkdir -p /var/lib/mscv /tmp/iceoryx2 \
    && chown mscv:mscv /var/lib/mscv /tmp/iceoryx2

ENV MSCV_ASSETS_DIR=/usr/local/share/mscv/assets
USER 10001:10001
WORKDIR /var/lib/mscv
CMD ["learner", "--help"]
