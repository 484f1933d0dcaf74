# occdiff deployment: one Zenoh router, prediction server replicas, simulated robots, optional Prometheus.
#
#   docker compose --profile gpu up -d --build          # servers on the NVIDIA GPU (default model: models/occdiff-cpu)
#   docker compose --profile cpu up -d --build          # servers on CPU only
#   docker compose --profile gpu --profile monitoring up -d   # + Prometheus on 127.0.0.1:9090
#   docker compose --profile gpu up -d --scale server=4       # more replicas
#
# The same fleet with mutual TLS and the router's access control (docs/security.md), from the files of
#   occdiff security init --robots 4 --hosts router,WORKSTATION --paths-as /etc/occdiff/zenoh --out security
#   sudo chown -R 10001:10001 security                   # Linux: the containers' user reads the keys
#   docker compose --profile secure up -d --build       # GPU servers; --profile secure-cpu on CPU only
# A profile chooses the whole fleet: open (gpu, cpu) or secure (secure, secure-cpu), never both at once.
#
# Robots find servers through the router by their Zenoh liveliness tokens and spread requests over every
# live replica; a replica that dies drops out within milliseconds and its requests go to the others.
# Host-side settings are the OCCDIFF_DEPLOY_* variables below (shell or a .env file next to this file);
# inside the containers the servers and the router read OCCDIFF_* environment, the robots their flags
# (plus OCCDIFF_API_TOKEN). docs/deployment.md explains it all.
name: occdiff

x-server-environment: &server-environment
  OCCDIFF_MODEL: ${OCCDIFF_DEPLOY_MODEL:-/opt/occdiff/models/occdiff-cpu}
  OCCDIFF_HTTP: 0.0.0.0:8000
  OCCDIFF_ZENOH: tcp/router:7447
  OCCDIFF_ZENOH_MODE: client
  OCCDIFF_MAX_BATCH_SAMPLES: ${OCCDIFF_DEPLOY_MAX_BATCH_SAMPLES:-8}
  OCCDIFF_MAX_WAIT_MS: "10"
  # room for every robot's outstanding samples: when a replica dies, the survivors take its queue
  # instead of shedding it (raise with the number of robots; beyond this the server sheds, by design)
  OCCDIFF_MAX_QUEUE_SAMPLES: ${OCCDIFF_DEPLOY_MAX_QUEUE_SAMPLES:-32}
  # off by default; on a CPU-only workstation 4x with max batch 2 (docs/server.md, --latency-budget):
  # Nx = N full-batch compute times, measured by each server at start, so it fits any CPU
  OCCDIFF_LATENCY_BUDGET: ${OCCDIFF_DEPLOY_LATENCY_BUDGET:-off}
  # auto: bf16 on a CUDA device that has it, else float32; bf16 on a CPU only where it is probed to run
  OCCDIFF_PRECISION: ${OCCDIFF_DEPLOY_PRECISION:-auto}
  OCCDIFF_DRAIN_TIMEOUT_S: "30"
  OCCDIFF_LOG_LEVEL: ${OCCDIFF_DEPLOY_LOG_LEVEL:-info}
  # empty: no token; set one before exposing HTTP beyond this host (docs/deployment.md)
  OCCDIFF_API_TOKEN: ${OCCDIFF_DEPLOY_API_TOKEN:-}

x-router: &router
  image: occdiff-client:latest
  build:
    context: .
    dockerfile: docker/client.Dockerfile
  command: ["router"]
  ports:
    # robots on the network connect here (tcp/WORKSTATION:7447, tls/WORKSTATION:7447 when secure)
    - "${OCCDIFF_DEPLOY_ZENOH_PORT:-7447}:7447"
  restart: unless-stopped
  healthcheck:
    test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), timeout=3).close()"]
    interval: 10s
    timeout: 5s
    retries: 3

x-server: &server
  command: ["serve"]
  depends_on:
    router:
      condition: service_started
  ports:
    # one host port per replica; robots outside Docker use these for the HTTP fallback
    - "${OCCDIFF_DEPLOY_HTTP_PORTS:-8000-8003}:8000"
  networks:
    default:
      # the HTTP fallback and Prometheus reach every replica of either profile by this one name
      aliases: [predictor]
  restart: unless-stopped
  # longer than OCCDIFF_DRAIN_TIMEOUT_S: queued work is answered before the container stops
  stop_grace_period: 40s

x-robot: &robot
  profiles: [gpu, cpu]
  image: occdiff-client:latest
  build:
    context: .
    dockerfile: docker/client.Dockerfile
  depends_on:
    router:
      condition: service_started
  volumes:
    - reports:/reports
  restart: on-failure

x-robot-environment: &robot-environment
  # the HTTP fallback's bearer token (the robots' other settings are their command's flags)
  OCCDIFF_API_TOKEN: ${OCCDIFF_DEPLOY_API_TOKEN:-}

x-server-secure-environment: &server-secure-environment
  <<: *server-environment
  OCCDIFF_ZENOH: tls/router:7447
  OCCDIFF_ZENOH_CONFIG: /etc/occdiff/zenoh/server.json5

x-server-secure: &server-secure
  <<: *server
  depends_on:
    router-secure:
      condition: service_started
  ports:
    # HTTP only from the workstation itself (one port per replica)
    - "127.0.0.1:${OCCDIFF_DEPLOY_HTTP_PORTS:-8000-8003}:8000"
  volumes:
    - ./security:/etc/occdiff/zenoh:ro

x-robot-secure: &robot-secure
  <<: *robot
  profiles: [secure, secure-cpu]
  depends_on:
    router-secure:
      condition: service_started
  volumes:
    - reports:/reports
    - ./security:/etc/occdiff/zenoh:ro

services:
  router:
    <<: *router
    profiles: [gpu, cpu]
    environment:
      OCCDIFF_ROUTER_LISTEN: tcp/0.0.0.0:7447

  server:
    <<: *server
    profiles: [gpu]
    image: occdiff-server:cuda
    build:
      context: .
      dockerfile: docker/server.Dockerfile
      args:
        VARIANT: cuda
    environment:
      <<: *server-environment
      OCCDIFF_DEVICE: cuda
    deploy:
      replicas: ${OCCDIFF_DEPLOY_REPLICAS:-2}
      resources:
        reservations:
          devices:
            # each replica reserves one GPU; on a one-GPU workstation the replicas share it
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  server-cpu:
    <<: *server
    profiles: [cpu]
    image: occdiff-server:cpu
    build:
      context: .
      dockerfile: docker/server.Dockerfile
      args:
        VARIANT: cpu
    environment:
      <<: *server-environment
      OCCDIFF_DEVICE: cpu
      OCCDIFF_THREADS: ${OCCDIFF_DEPLOY_CPU_THREADS:-2}
    deploy:
      replicas: ${OCCDIFF_DEPLOY_REPLICAS:-2}

  robot-1:
    <<: *robot
    # Zenoh through the router first; HTTP to any server replica (alias `predictor`) as the fallback
    command: ["robot", "--robot-id", "robot-1", "--world", "env2",
              "--server", "tcp/router:7447", "--server", "http://predictor:8000",
              "--out", "/reports/robot-1", "--no-progress"]
    environment:
      <<: *robot-environment

  robot-2:
    <<: *robot
    # Zenoh through the router first; HTTP to any server replica (alias `predictor`) as the fallback
    command: ["robot", "--robot-id", "robot-2", "--world", "env2",
              "--server", "tcp/router:7447", "--server", "http://predictor:8000",
              "--out", "/reports/robot-2", "--no-progress"]
    environment:
      <<: *robot-environment

  # ---- the secure fleet: every Zenoh link is mutual TLS, the router applies the access control of
  # `occdiff security init` (run with --paths-as /etc/occdiff/zenoh; docs/security.md). Robots speak Zenoh
  # only: HTTP has no per-robot identity, so the servers' HTTP is published on the host's loopback only.

  router-secure:
    <<: *router
    profiles: [secure, secure-cpu]
    environment:
      OCCDIFF_ROUTER_LISTEN: tls/0.0.0.0:7447
      OCCDIFF_ZENOH_CONFIG: /etc/occdiff/zenoh/router.json5
    volumes:
      - ./security:/etc/occdiff/zenoh:ro
    networks:
      default:
        # the name the servers and robots dial, and the router certificate's (--hosts router,...)
        aliases: [router]

  server-secure:
    <<: *server-secure
    profiles: [secure]
    image: occdiff-server:cuda
    build:
      context: .
      dockerfile: docker/server.Dockerfile
      args:
        VARIANT: cuda
    environment:
      <<: *server-secure-environment
      OCCDIFF_DEVICE: cuda
    deploy:
      replicas: ${OCCDIFF_DEPLOY_REPLICAS:-2}
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  server-cpu-secure:
    <<: *server-secure
    profiles: [secure-cpu]
    image: occdiff-server:cpu
    build:
      context: .
      dockerfile: docker/server.Dockerfile
      args:
        VARIANT: cpu
    environment:
      <<: *server-secure-environment
      OCCDIFF_DEVICE: cpu
      OCCDIFF_THREADS: ${OCCDIFF_DEPLOY_CPU_THREADS:-2}
    deploy:
      replicas: ${OCCDIFF_DEPLOY_REPLICAS:-2}

  robot-secure-1:
    <<: *robot-secure
    command: ["robot", "--robot-id", "robot-1", "--world", "env2",
              "--server", "tls/router:7447", "--zenoh-config", "/etc/occdiff/zenoh/robot-1.json5",
              "--out", "/reports/robot-1", "--no-progress"]

  robot-secure-2:
    <<: *robot-secure
    command: ["robot", "--robot-id", "robot-2", "--world", "env2",
              "--server", "tls/router:7447", "--zenoh-config", "/etc/occdiff/zenoh/robot-2.json5",
              "--out", "/reports/robot-2", "--no-progress"]

  robot-secure-3:
    <<: *robot-secure
    command: ["robot", "--robot-id", "robot-3", "--world", "env2",
              "--server", "tls/router:7447", "--zenoh-config", "/etc/occdiff/zenoh/robot-3.json5",
              "--out", "/reports/robot-3", "--no-progress"]

  robot-secure-4:
    <<: *robot-secure
    command: ["robot", "--robot-id", "robot-4", "--world", "env2",
              "--server", "tls/router:7447", "--zenoh-config", "/etc/occdiff/zenoh/robot-4.json5",
              "--out", "/reports/robot-4", "--no-progress"]

  prometheus:
    profiles: [monitoring]
    image: prom/prometheus:v3.5.0
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./docker/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:${OCCDIFF_DEPLOY_PROMETHEUS_PORT:-9090}:9090"
    restart: unless-stopped

volumes:
  reports: {}
  prometheus-data: {}
