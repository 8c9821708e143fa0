# Services that exist today (issue #2): the source and the recorder. Zenoh endpoints come
# from the environment (BRONCHOVO_ZENOH_*), read by shared/zenoh_config.py. The
# perception image, the observer, healthchecks and the router land with issue #7.
x-zenoh-env: &zenoh-env
  BRONCHOVO_ZENOH_MODE: ${BRONCHOVO_ZENOH_MODE:-peer}
  BRONCHOVO_SCOPE: ${BRONCHOVO_SCOPE:-default}

services:
  source:
    build: { context: ., dockerfile: docker/cart.Dockerfile }
    image: bronchovo-cart:0.1.0
    command: ["services.source", "--source", "${BRONCHOVO_SOURCE:-mcap:/recordings/input.mcap}"]
    environment:
      <<: *zenoh-env
      BRONCHOVO_ZENOH_LISTEN: tcp/0.0.0.0:7447
      BRONCHOVO_ZENOH_CONNECT: tcp/recorder:7448
    volumes: ["./recordings:/recordings"]
  recorder:
    image: bronchovo-cart:0.1.0
    command: ["services.recorder", "--out", "/recordings/session.mcap"]
    environment:
      <<: *zenoh-env
      BRONCHOVO_ZENOH_LISTEN: tcp/0.0.0.0:7448
      BRONCHOVO_ZENOH_CONNECT: tcp/source:7447
    volumes: ["./recordings:/recordings"]
