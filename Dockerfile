# One image for every service of docker-compose.yml: the project on the rayproject/ray image of the
# Ray version pyproject.toml pins, with OSMesa for headless rendering.
# The GPU variant (docs/gpu.md): --build-arg RAY_VARIANT=gpu --build-arg EXTRAS=gpu
#   --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 (the CUDA torch for your driver).
ARG RAY_VERSION=2.61.0
ARG RAY_VARIANT=cpu
FROM rayproject/ray:${RAY_VERSION}-py311-${RAY_VARIANT}

USER root
RUN apt-get update \
    && apt-get install -y --no-install-recommends libosmesa6 \
    && rm -rf /var/lib/apt/lists/*
USER ray

WORKDIR /home/ray/sumo-pc
COPY --chown=ray:users . .
# torch is pinned to its CPU build; this index serves it for Linux (PyPI's default build is CUDA).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
# Extras of pyproject.toml to install too: empty, or gpu (MuJoCo Warp).
ARG EXTRAS=
RUN pip install --no-cache-dir --extra-index-url "${TORCH_INDEX}" -e ".${EXTRAS:+[${EXTRAS}]}"

ENV MUJOCO_GL=osmesa
