# The SelfDreamer stack with identities: mTLS, the router's access control (default deny) and
# signed weights. The same services as compose.yaml; what differs is marked "secure:".
#
#   As local processes:  selfdreamer-launch --secure DIR [--scale edge=N]
#                        (creates DIR with `selfdreamer-secure init` when it does not exist, with
#                        edges edge-1..edge-N, and reads the run's statistics as DIR/dashboard)
#   In containers:       selfdreamer-secure init secrets --edges edge-1 --host cloud --host localhost
#                        SD_SECURE=$PWD/secrets docker compose -f deploy/compose.secure.yaml up --build
#
# Each edge needs its own identity, and replicas of one service share their command line: the
# launcher gives replica i the folder DIR/edges/edge-i (2 edges unless SD_EDGES says otherwise); in
# Docker, SD_EDGE_ID picks the one folder all replicas would share, so Docker runs one replica
# (SD_EDGES=1; a second one would find the outbox in use and exit), or run the edges on the robots,
# each with its own DIR/edges/<id> folder: see the README. Its outbox, /outbox/<id> on the named
# volume `outbox`, outlives `docker compose down`. The variables are those of compose.yaml.
name: selfdreamer-secure

x-selfdreamer:                    # read by selfdreamer-launch only (Docker ignores x- keys)
  run: ${SD_RUN:-default}
  endpoint: tls/${SD_CLOUD_HOST:-cloud}:${SD_ZENOH_PORT:-7447}   # secure: where the launcher reads stats
  secure: ${SD_SECURE:?set SD_SECURE to a folder made by selfdreamer-secure init}/dashboard
  dashboard: http://127.0.0.1:${SD_DASHBOARD_PORT:-8080}/
  local-env:
    SD_CLOUD_HOST: localhost      # secure: a name in the cloud certificate's subjectAltName
    SD_BIND_HOST: 127.0.0.1
    SD_OUTBOX: /logdir/outbox
    SD_EDGES: 2                   # edge-1 and edge-2 locally; one replica (SD_EDGE_ID) in Docker
    SD_EDGE_MOUNT: ""             # secure: locally replica i reads DIR/edges/edge-i (in Docker: only SD_EDGE_ID's)

x-stack: &stack
  image: selfdreamer:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  environment:
    MUJOCO_GL: egl
    PYTHONUNBUFFERED: "1"
  volumes:
    - ${SD_LOGDIR:-../runs/compose}:/logdir
  init: true

services:
  cloud:
    <<: *stack
    volumes:                      # secure: each service sees its own identity folder only (not ca.key)
      - ${SD_LOGDIR:-../runs/compose}:/logdir
      - ${SD_SECURE:?set SD_SECURE to a folder made by selfdreamer-secure init}/cloud:/secure/cloud:ro
    command:
      - selfdreamer-cloud
      - --preset
      - ${SD_PRESET:-small}
      - --config=${SD_CONFIG:-}
      - --algo
      - ${SD_ALGO:-selfdreamer}
      - --device
      - ${SD_DEVICE:-cpu}
      - --run-id
      - ${SD_RUN:-default}
      - --set
      - env.task=${SD_TASK:-finger_spin}
      - --listen                  # secure: tls/ only
      - tls/${SD_BIND_HOST:-0.0.0.0}:${SD_ZENOH_PORT:-7447}
      - --secure                  # secure: certificate, access control, weights signing key
      - /secure/cloud
      - --workers
      - ${SD_WORKERS:-2}
      - --learners                # data-parallel learner ranks (README "Several learners")
      - ${SD_LEARNERS:-1}
      - --logdir
      - /logdir/cloud
    shm_size: 1gb
    ports:
      - ${SD_PUBLISH_HOST:-127.0.0.1}:${SD_ZENOH_PORT:-7447}:${SD_ZENOH_PORT:-7447}
    healthcheck:                  # secure: the probe holds the cloud's identity inside its container
      test: ["CMD", "selfdreamer-launch", "probe", "tls/localhost:${SD_ZENOH_PORT:-7447}",
             "--run-id", "${SD_RUN:-default}", "--alive", "cloud", "--timeout", "3",
             "--secure", "/secure/cloud"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 300s
      start_interval: 1s
    restart: on-failure:3
    stop_grace_period: 20s

  edge:
    <<: *stack
    volumes:
      - ${SD_LOGDIR:-../runs/compose}:/logdir
      - ${SD_SECURE:?set SD_SECURE to a folder made by selfdreamer-secure init}/edges${SD_EDGE_MOUNT-/${SD_EDGE_ID:-edge-1}}:/secure/edges${SD_EDGE_MOUNT-/${SD_EDGE_ID:-edge-1}}:ro   # secure
      - outbox:/outbox
    command:
      - selfdreamer-edge
      - --server
      - tls/${SD_CLOUD_HOST:-cloud}:${SD_ZENOH_PORT:-7447}
      - --secure                  # secure: the edge id is its certificate's common name
      - /secure/edges/${SD_INSTANCE:-${SD_EDGE_ID:-edge-1}}
      - --preset
      - ${SD_PRESET:-small}
      - --config=${SD_CONFIG:-}
      - --set
      - agent.algo=${SD_ALGO:-selfdreamer}
      - --run-id
      - ${SD_RUN:-default}
      - --task
      - ${SD_TASK:-finger_spin}
      - --mask-period
      - ${SD_MASK_PERIOD:-2}
      - --seed
      - ${SD_REPLICA:-auto}
      - --outbox
      - ${SD_OUTBOX:-/outbox}/${SD_INSTANCE:-${SD_EDGE_ID:-edge-1}}
      - --set
      - edge.max_cloud_lag=${SD_MAX_CLOUD_LAG:-50}
      - --set                     # yield the cores to a learner on the same machine (deploy/compose.yaml)
      - edge.nice=${SD_EDGE_NICE:-10}
    deploy:
      replicas: ${SD_EDGES:-1}
    depends_on:
      cloud:
        condition: service_healthy
    restart: on-failure:5
    stop_grace_period: 10s

  dashboard:
    <<: *stack
    volumes:
      - ${SD_LOGDIR:-../runs/compose}:/logdir
      - ${SD_SECURE:?set SD_SECURE to a folder made by selfdreamer-secure init}/dashboard:/secure/dashboard:ro   # secure
    command:
      - python
      - -m
      - selfdreamer.deploy.dashboard
      - --connect
      - tls/${SD_CLOUD_HOST:-cloud}:${SD_ZENOH_PORT:-7447}
      - --secure                  # secure: the read-only identity (statistics and presence only)
      - /secure/dashboard
      - --run-id
      - ${SD_RUN:-default}
      - --logdir                  # the cloud's metrics.jsonl: history from the run's start after a restart
      - /logdir/cloud
      - --http
      - ${SD_BIND_HOST:-0.0.0.0}:${SD_DASHBOARD_PORT:-8080}
    ports:
      - ${SD_PUBLISH_HOST:-127.0.0.1}:${SD_DASHBOARD_PORT:-8080}:${SD_DASHBOARD_PORT:-8080}
    depends_on:
      cloud:
        condition: service_started
    restart: on-failure:3
    stop_grace_period: 5s

volumes:
  outbox: {}
