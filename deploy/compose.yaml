# The SelfDreamer stack: one cloud learner (with the Zenoh router inside), N edges, a live dashboard.
#
#   In containers:       docker compose -f deploy/compose.yaml up --build
#   As local processes:  selfdreamer-launch deploy/compose.yaml [--scale edge=N] [--logdir DIR]
#                        (or `bash deploy/run.sh`, which also sets up the virtual environment)
#
# Both read this file. Knobs are environment variables with the defaults written below, e.g.
#   SD_EDGES=4 SD_TASK=reacher_easy SD_PRESET=small docker compose -f deploy/compose.yaml up
# (the launcher: -e SD_TASK=reacher_easy, --scale edge=4). SD_ALGO (selfdreamer | dreamerpro |
# dreamer | tpc), SD_DEVICE (cpu | cuda), SD_CONFIG (a YAML config file for cloud and edges; a path
# under /logdir is the same file in both worlds), SD_PRESET, SD_TASK, SD_MASK_PERIOD, SD_WORKERS
# (ingest workers: 2 in Docker; the launcher's default follows the machine's cores), SD_LEARNERS
# (data-parallel learner ranks, 1), SD_EDGE_NICE (the edges' CPU priority below the learner's, 10).
#
# Edges: the launcher names replica i edge-i with seed i and outbox <logdir>/outbox/edge-i. Docker
# gives replicas no index; the image's entrypoint gives them the same names, seeds and outboxes,
# edge-N for the lowest slot N of the named volume `outbox` that no running edge holds, so an edge
# keeps its id and its unsent chunks across `docker compose down` and `up` (`down -v` deletes them).
# In Docker the services reach each other by service name (`cloud`) and listen on all interfaces
# of their container, whose ports are published on the host's loopback (SD_PUBLISH_HOST=0.0.0.0
# opens them to other machines). The launcher takes `x-selfdreamer.local-env` instead, so that on
# one host everything talks over 127.0.0.1 and nothing listens beyond loopback
# (SD_BIND_HOST=0.0.0.0 opens the cloud's router and the dashboard to other machines).
name: selfdreamer

x-selfdreamer:                    # read by selfdreamer-launch only (Docker ignores x- keys)
  run: ${SD_RUN:-default}
  endpoint: tcp/${SD_CLOUD_HOST:-cloud}:${SD_ZENOH_PORT:-7447}   # where the launcher reads stats
  dashboard: http://127.0.0.1:${SD_DASHBOARD_PORT:-8080}/
  local-env:
    SD_CLOUD_HOST: 127.0.0.1
    SD_BIND_HOST: 127.0.0.1
    SD_OUTBOX: /logdir/outbox     # edges' outboxes in the logdir (in Docker: the named volume)

x-stack: &stack                   # what every service shares: one image, its environment, the logdir
  image: selfdreamer:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  environment:
    MUJOCO_GL: egl
    PYTHONUNBUFFERED: "1"
  volumes:
    - ${SD_LOGDIR:-../runs/compose}:/logdir
  init: true                      # a real PID 1 that forwards SIGTERM and reaps the cloud's workers

services:
  cloud:
    <<: *stack
    command:
      - selfdreamer-cloud
      - --preset
      - ${SD_PRESET:-small}
      - --config=${SD_CONFIG:-}   # empty: none
      - --algo
      - ${SD_ALGO:-selfdreamer}
      - --device                  # cuda: a CUDA build of torch (and in Docker a GPU for the container)
      - ${SD_DEVICE:-cpu}
      - --run-id
      - ${SD_RUN:-default}
      - --set
      - env.task=${SD_TASK:-finger_spin}   # the cloud refuses chunks of any other task
      - --listen
      - tcp/${SD_BIND_HOST:-0.0.0.0}:${SD_ZENOH_PORT:-7447}
      - --workers
      - ${SD_WORKERS:-2}
      - --learners                # data-parallel learner ranks (README "Several learners")
      - ${SD_LEARNERS:-1}
      - --logdir
      - /logdir/cloud
    shm_size: 1gb                 # batch workers hand batches over in /dev/shm (Docker's default is 64 MB;
                                  # a paper-preset batch is 31 MB, cloud.prefetch of them per batch worker)
    ports:                        # published on the host's loopback unless SD_PUBLISH_HOST=0.0.0.0
      - ${SD_PUBLISH_HOST:-127.0.0.1}:${SD_ZENOH_PORT:-7447}:${SD_ZENOH_PORT:-7447}   # edges connect here
    healthcheck:                  # healthy = the cloud's liveliness token is visible on its router
      test: ["CMD", "selfdreamer-launch", "probe", "tcp/127.0.0.1:${SD_ZENOH_PORT:-7447}",
             "--run-id", "${SD_RUN:-default}", "--alive", "cloud", "--timeout", "3"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 300s          # first start imports torch and builds the model
      start_interval: 1s
    restart: on-failure:3
    stop_grace_period: 20s        # time to finish a checkpoint

  edge:
    <<: *stack
    volumes:                      # (a merge key does not merge lists: the logdir again)
      - ${SD_LOGDIR:-../runs/compose}:/logdir
      - outbox:/outbox            # Docker: a named volume; the launcher: <logdir>/volumes/outbox
    command:
      - selfdreamer-edge
      - --server
      - tcp/${SD_CLOUD_HOST:-cloud}:${SD_ZENOH_PORT:-7447}
      - --preset                  # the same model as the cloud's, or weights are refused
      - ${SD_PRESET:-small}
      - --config=${SD_CONFIG:-}
      - --set                     # TPC's model differs (rssm.posterior): the edge builds the same
      - agent.algo=${SD_ALGO:-selfdreamer}
      - --run-id
      - ${SD_RUN:-default}
      - --task
      - ${SD_TASK:-finger_spin}
      - --mask-period
      - ${SD_MASK_PERIOD:-2}
      - --edge-id
      - ${SD_INSTANCE:-}          # the launcher's edge-1, edge-2, ...; in Docker empty: the entrypoint's edge-N
      - --seed                    # replicas must not replay each other's episodes: i for edge-i (in Docker
      - ${SD_REPLICA:-auto}       # the entrypoint's N; without it, derived from the edge id)
      - --outbox                  # per replica: <logdir>/outbox/edge-i locally, /outbox/edge-N in Docker
      - ${SD_OUTBOX:-/outbox}/${SD_INSTANCE:-edge}
      - --set                     # pause between episodes while the learner owes more updates than
      - edge.max_cloud_lag=${SD_MAX_CLOUD_LAG:-50}   # this: a CPU learner then still trains at the
                                  # train ratio on data from recent policies (0 = never pause)
      - --set                     # a lower CPU priority than the learner's: on one machine the edges,
      - edge.nice=${SD_EDGE_NICE:-10}   # which outrun a CPU learner anyway, yield the cores to it
    deploy:
      replicas: ${SD_EDGES:-2}
    depends_on:
      cloud:
        condition: service_healthy
    restart: on-failure:5
    stop_grace_period: 10s

  dashboard:
    <<: *stack
    command:
      - python
      - -m
      - selfdreamer.deploy.dashboard
      - --connect
      - tcp/${SD_CLOUD_HOST:-cloud}:${SD_ZENOH_PORT:-7447}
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
        condition: service_started   # it serves at once and connects when the router is up
    restart: on-failure:3
    stop_grace_period: 5s

volumes:
  outbox: {}                      # the edges' unsent chunks; kept by `docker compose down`
