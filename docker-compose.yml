# sumo-pc on Docker: a Ray head (dashboard on 8265), scalable Ray workers, the league service, and
# MinIO (S3-compatible) holding the league, all on the image of ./Dockerfile.
#
#   export RAY_AUTH_TOKEN=$(openssl rand -hex 32)     # Ray >= 2.61 authenticates by token
#   export LEAGUE_TOKEN=$(openssl rand -hex 32)       # the league API's POST and DELETE requests
#   export MINIO_USER=sumo MINIO_PASSWORD=$(openssl rand -hex 24)
#   docker compose up --build -d --scale ray-worker=4
#   docker compose exec ray-head ray job submit -- \
#       python selfplay/train.py --num-workers 4 --league s3://league/league --s3-endpoint minio:9000 \
#       --league-service league
#   open http://localhost:8000/   (league standings)   http://localhost:8265/   (Ray dashboard)
#
# The image holds the project in its WORKDIR, so a job needs no --working-dir (pass one to run code
# changed since the image was built). Every setting below is a variable with a default, so the same
# commands run elsewhere: tests/test_compose.py runs them on 127.0.0.1 with moto in MinIO's place.
# Secrets have no defaults: compose refuses to start without them. Published ports listen on this
# machine only (BIND_ADDRESS, default 127.0.0.1); set BIND_ADDRESS=0.0.0.0 only behind a firewall.

x-sumo: &sumo
  image: sumo-pc:latest
  build: .
  shm_size: 4gb          # Ray's object store lives in /dev/shm
  environment: &sumo-env
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN to a secret, e.g. from openssl rand -hex 32}
    AWS_ACCESS_KEY_ID: ${MINIO_USER:?set MINIO_USER to MinIO's user name}
    AWS_SECRET_ACCESS_KEY: ${MINIO_PASSWORD:?set MINIO_PASSWORD to a secret, e.g. from openssl rand -hex 24}
    AWS_DEFAULT_REGION: us-east-1
    MUJOCO_GL: osmesa

services:
  minio:
    image: minio/minio:latest
    command: server /data --address :${MINIO_PORT:-9000} --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_USER:?set MINIO_USER to MinIO's user name}
      MINIO_ROOT_PASSWORD: ${MINIO_PASSWORD:?set MINIO_PASSWORD to a secret, e.g. from openssl rand -hex 24}
    ports: ["${BIND_ADDRESS:-127.0.0.1}:${MINIO_PORT:-9000}:${MINIO_PORT:-9000}", "${BIND_ADDRESS:-127.0.0.1}:9001:9001"]
    volumes: [minio-data:/data]

  ray-head:
    <<: *sumo
    command: >-
      ray start --head --block --port ${RAY_PORT:-6379}
      --dashboard-host ${RAY_DASHBOARD_HOST:-0.0.0.0} --dashboard-port ${RAY_DASHBOARD_PORT:-8265}
      --num-cpus ${HEAD_CPUS:-2} --disable-usage-stats
    ports: ["${BIND_ADDRESS:-127.0.0.1}:${RAY_DASHBOARD_PORT:-8265}:${RAY_DASHBOARD_PORT:-8265}"]

  ray-worker:
    <<: *sumo
    command: >-
      ray start --address ${RAY_HEAD_HOST:-ray-head}:${RAY_PORT:-6379} --block
      --num-cpus ${WORKER_CPUS:-2} --disable-usage-stats
    depends_on: [ray-head]
    deploy:
      replicas: 1        # docker compose up --scale ray-worker=N

  league:
    <<: *sumo
    command: >-
      python -m services.league_service --league s3://${LEAGUE_BUCKET:-league}/league
      --s3-endpoint ${MINIO_HOST:-minio}:${MINIO_PORT:-9000} --name league
      --http ${LEAGUE_HOST:-0.0.0.0}:${LEAGUE_PORT:-8000} --auto-tournaments
      --games ${AUTO_GAMES:-30} --max-steps ${AUTO_MAX_STEPS:-5000}
    environment:
      <<: *sumo-env
      RAY_ADDRESS: ${RAY_HEAD_HOST:-ray-head}:${RAY_PORT:-6379}
      LEAGUE_TOKEN: ${LEAGUE_TOKEN:?set LEAGUE_TOKEN to a secret, e.g. from openssl rand -hex 32}
    depends_on: [ray-head, minio]
    ports: ["${BIND_ADDRESS:-127.0.0.1}:${LEAGUE_PORT:-8000}:${LEAGUE_PORT:-8000}"]

volumes:
  minio-data: {}
