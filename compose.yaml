# The bronchovo deployment (issue #7): two images, six services, an optional Zenoh router.
# Step by step for one host and for two (GPU box + cart PC), every variable used below, and the
# reasoning: docs/deployment.md. Checked statically by tests/deploy/test_compose.py.
#
#   docker compose --profile all up -d          # everything on one host
#   docker compose --profile perception up -d   # GPU box: detector, depth, vo
#   docker compose --profile cart up -d         # cart PC: source, observer, recorder
#   docker compose --profile router up -d       # add a standalone zenohd (docker/compose.router.yaml)
#
# The bus is the one `bronchovo up` and deploy/zenoh use: every service a Zenoh peer on its own
# port, one direct link per pair of services. Direct links matter twice: Zenoh peers do not forward
# for each other, and the access-control policy of deploy/zenoh judges a message by the identity
# of the link it came in on. Ports, in pipeline order:
#   source 7447, detector 7448, depth 7449, vo 7450, observer 7451, recorder 7452.
# Within a host, services dial each other by compose service name. Between hosts only the cart
# dials: source, observer and recorder each dial detector, depth and vo at
# BRONCHOVO_PERCEPTION_HOST (default: their service names, for one host), so the GPU box publishes
# 7448-7450 (on BRONCHOVO_PERCEPTION_PUBLISH_IP) and the cart publishes nothing to the network.
# BRONCHOVO_ZENOH_PROTOCOL=tls turns every link into mutual TLS with each service's rendered
# config from ./secrets/zenoh (deploy/zenoh/README.md). Every default publishes on 127.0.0.1 only.

name: bronchovo

include:
  # The standalone router lives in its own file, so a third machine can run it alone:
  # docker compose --project-directory . -f docker/compose.router.yaml up -d
  - path: docker/compose.router.yaml
    project_directory: .

x-cart-build: &cart-build
  context: .
  dockerfile: docker/cart.Dockerfile

x-perception-build: &perception-build
  context: .
  dockerfile: docker/perception.Dockerfile

# What every bronchovo container shares: a read-only root file system (writes go to /tmp or a
# volume), no capabilities, tini as PID 1 (SIGTERM reaches the service, which stops cleanly), and
# bounded logs so a long session cannot fill the cart PC's disk.
x-service: &service
  read_only: true
  tmpfs: [/tmp]
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]
  init: true
  stop_grace_period: 15s
  logging:
    driver: json-file
    options: { max-size: 10m, max-file: "3" }

x-bus-env: &bus-env
  BRONCHOVO_ZENOH_MODE: peer
  BRONCHOVO_PREFIX: ${BRONCHOVO_PREFIX:-bronchovo}
  BRONCHOVO_SCOPE: ${BRONCHOVO_SCOPE:-default}
  BRONCHOVO_ZENOH_CFG: ${BRONCHOVO_ZENOH_CFG:-}

# Healthchecks: `bronchovo health <service>` dials the service itself as a Zenoh client that listens
# nowhere (the service's listen endpoint is in the environment it inherits, and a second bind would
# fail), with the service's own config, and exits 0 once the service's liveliness token is there.
x-health: &health
  interval: 30s
  timeout: 15s
  retries: 3
  start_period: 60s
  start_interval: 5s

x-perception-health: &perception-health
  <<: *health
  start_period: 180s # the detector and the depth network load their weights first

x-gpu: &gpu
  resources:
    reservations:
      devices:
        - driver: nvidia
          count: 1
          capabilities: [gpu]

services:
  # --- perception host (GPU box) -----------------------------------------------------------------
  detector:
    <<: *service
    build: *perception-build
    image: bronchovo-perception:0.1.0
    profiles: [perception, all]
    restart: unless-stopped
    command: ["services.detector", "--weights", "/app/models/${BRONCHOVO_DETECTOR_WEIGHTS:-lumen_yolov8n.pt}",
              "--device", "${BRONCHOVO_DEVICE:-auto}"]
    environment:
      <<: *bus-env
      BRONCHOVO_ZENOH_LISTEN: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7448
      BRONCHOVO_ZENOH_CONFIG: ${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/detector.json5}
    ports:
      - "${BRONCHOVO_PERCEPTION_PUBLISH_IP:-127.0.0.1}:7448:7448"
    volumes:
      - ${BRONCHOVO_MODELS_DIR:-./models}:/app/models:ro
      - ./secrets/zenoh:/app/secrets/zenoh:ro
    deploy: *gpu
    healthcheck:
      <<: *perception-health
      test: ["CMD", "bronchovo", "health", "detector", "--mode", "client",
             "--connect", "${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/detector:7448",
             "--cfg", "listen/endpoints:[]", "--timeout", "10"]

  depth:
    <<: *service
    build: *perception-build
    image: bronchovo-perception:0.1.0
    profiles: [perception, all]
    restart: unless-stopped
    command: ["services.depth", "--weights", "/app/models/${BRONCHOVO_DEPTH_WEIGHTS:-depth_unet.pt}",
              "--device", "${BRONCHOVO_DEVICE:-auto}",
              "--cfg", "connect/retry:{period_init_ms:100,period_max_ms:1000,period_increase_factor:2}"]
    environment:
      <<: *bus-env
      BRONCHOVO_ZENOH_LISTEN: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7449
      BRONCHOVO_ZENOH_CONNECT: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/detector:7448
      BRONCHOVO_ZENOH_CONFIG: ${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/depth.json5}
    ports:
      - "${BRONCHOVO_PERCEPTION_PUBLISH_IP:-127.0.0.1}:7449:7449"
    volumes:
      - ${BRONCHOVO_MODELS_DIR:-./models}:/app/models:ro
      - ./secrets/zenoh:/app/secrets/zenoh:ro
    deploy: *gpu
    healthcheck:
      <<: *perception-health
      test: ["CMD", "bronchovo", "health", "depth", "--mode", "client",
             "--connect", "${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/depth:7449",
             "--cfg", "listen/endpoints:[]", "--timeout", "10"]

  vo:
    <<: *service
    build: *perception-build
    image: bronchovo-perception:0.1.0
    profiles: [perception, all]
    restart: unless-stopped
    command: ["services.vo", "--backend", "${BRONCHOVO_VO_BACKEND:-flow}",
              "--cfg", "connect/retry:{period_init_ms:100,period_max_ms:1000,period_increase_factor:2}"]
    environment:
      <<: *bus-env
      BRONCHOVO_ZENOH_LISTEN: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7450
      BRONCHOVO_ZENOH_CONNECT: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/detector:7448,${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/depth:7449
      BRONCHOVO_ZENOH_CONFIG: ${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/vo.json5}
    ports:
      - "${BRONCHOVO_PERCEPTION_PUBLISH_IP:-127.0.0.1}:7450:7450"
    volumes:
      - ./secrets/zenoh:/app/secrets/zenoh:ro
    healthcheck:
      <<: *perception-health
      test: ["CMD", "bronchovo", "health", "vo", "--mode", "client",
             "--connect", "${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/vo:7450",
             "--cfg", "listen/endpoints:[]", "--timeout", "10"]

  # --- cart PC -------------------------------------------------------------------------------------
  source:
    <<: *service
    build: *cart-build
    image: bronchovo-cart:0.1.0
    profiles: [cart, all]
    # A replayed file ends with exit 0 and stays ended; a crash (or a camera that went away) restarts.
    restart: on-failure
    # Frame 0 waits until every consumer is on the bus (up to 5 min: the GPU box may come up later).
    # --restamp gives replayed frames fresh stamps, so latency and the REST pose's age are live.
    command: ["services.source", "--source", "${BRONCHOVO_SOURCE:-mcap:/input/input.mcap}",
              "--rate", "${BRONCHOVO_SOURCE_RATE:-orig}", "--restamp",
              "--wait-for", "detector,depth,vo,observer,recorder", "--wait-timeout", "300",
              "--cfg", "connect/retry:{period_init_ms:100,period_max_ms:1000,period_increase_factor:2}"]
    environment:
      <<: *bus-env
      BRONCHOVO_ZENOH_LISTEN: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7447
      BRONCHOVO_ZENOH_CONNECT: "\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-detector}:7448,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-depth}:7449,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-vo}:7450"
      BRONCHOVO_ZENOH_CONFIG: ${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/source.json5}
    volumes:
      - ${BRONCHOVO_INPUT:-./input}:/input:ro
      - ./secrets/zenoh:/app/secrets/zenoh:ro
    healthcheck:
      <<: *health
      test: ["CMD", "bronchovo", "health", "source", "--mode", "client",
             "--connect", "${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/source:7447",
             "--cfg", "listen/endpoints:[]", "--timeout", "10"]

  observer:
    <<: *service
    build: *cart-build
    image: bronchovo-cart:0.1.0
    profiles: [cart, all]
    restart: unless-stopped
    # REST binds every interface inside the container (the port is published on the host's
    # loopback only, by default) and therefore requires the bearer token: the api_token secret.
    command: ["services.observer", "--gains", "${BRONCHOVO_OBSERVER_GAINS:-paper}",
              "--http-host", "0.0.0.0", "--http-port", "8080",
              "--cfg", "connect/retry:{period_init_ms:100,period_max_ms:1000,period_increase_factor:2}"]
    environment:
      <<: *bus-env
      BRONCHOVO_ZENOH_LISTEN: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7451
      BRONCHOVO_ZENOH_CONNECT: "\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/source:7447,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-detector}:7448,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-depth}:7449,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-vo}:7450"
      BRONCHOVO_ZENOH_CONFIG: ${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/observer.json5}
      BRONCHOVO_API_TOKEN_FILE: /run/secrets/api_token
      # The estimate's checkpoint, on a volume: /tmp is a tmpfs, emptied when the container restarts,
      # which is exactly when the checkpoint is needed (services/observer/checkpoint.py).
      BRONCHOVO_CHECKPOINT: /state/observer.ckpt
    secrets: [api_token]
    ports:
      - "${BRONCHOVO_HTTP_PUBLISH:-127.0.0.1:8080}:8080"
      - "${BRONCHOVO_CART_PUBLISH:-127.0.0.1:7451}:7451" # Zenoh, for tools on the cart PC
    volumes:
      - observer-state:/state
      - ./secrets/zenoh:/app/secrets/zenoh:ro
    healthcheck:
      <<: *health
      test: ["CMD", "bronchovo", "health", "observer", "--mode", "client",
             "--connect", "${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/observer:7451",
             "--cfg", "listen/endpoints:[]", "--rest", "http://127.0.0.1:8080/health", "--timeout", "10"]

  recorder:
    <<: *service
    build: *cart-build
    image: bronchovo-cart:0.1.0
    profiles: [cart, all]
    restart: unless-stopped
    # Never overwrites: an existing file makes it write session-<id>.1.mcap, .2, ...
    command: ["services.recorder", "--out", "/recordings/session-${BRONCHOVO_SESSION:-default}.mcap",
              "--cfg", "connect/retry:{period_init_ms:100,period_max_ms:1000,period_increase_factor:2}"]
    environment:
      <<: *bus-env
      BRONCHOVO_ZENOH_LISTEN: ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/0.0.0.0:7452
      BRONCHOVO_ZENOH_CONNECT: "\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/source:7447,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-detector}:7448,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-depth}:7449,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/${BRONCHOVO_PERCEPTION_HOST:-vo}:7450,\
        ${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/observer:7451"
      BRONCHOVO_ZENOH_CONFIG: ${BRONCHOVO_ZENOH_PROTOCOL:+/app/secrets/zenoh/recorder.json5}
    volumes:
      - ${BRONCHOVO_RECORDINGS:-recordings}:/recordings
      - ./secrets/zenoh:/app/secrets/zenoh:ro
    healthcheck:
      <<: *health
      test: ["CMD", "bronchovo", "health", "recorder", "--mode", "client",
             "--connect", "${BRONCHOVO_ZENOH_PROTOCOL:-tcp}/recorder:7452",
             "--cfg", "listen/endpoints:[]", "--timeout", "10"]

volumes:
  recordings: {}
  observer-state: {}

secrets:
  # openssl rand -hex 32 > secrets/api_token (docs/deployment.md); secrets/ is gitignored.
  api_token:
    file: ./secrets/api_token
