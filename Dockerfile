# One image for every service of docker-compose.yml: the project on the rayproject/ray image of the
# Ray version pyproject.toml pins, with OSMesa for headless rendering.
ARG RAY_VERSION=2.61.0
FROM rayproject/ray:${RAY_VERSION}-py311-cpu

USER root
RUN apt-get update \
    && apt-get install -y --no-install-recommends libosmesa6 \
    && rm -rf /var/lib/apt/lists/*
USER ray

WORKDIR /home/ray/sumo-pc
COPY --chown=ray:users . .
# torch is pinned to its CPU build; this index serves it for Linux (PyPI's default build is CUDA).
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN pip install --no-cache-dir --extra-index-url "${TORCH_INDEX}" -e .

ENV MUJOCO_GL=osmesa
