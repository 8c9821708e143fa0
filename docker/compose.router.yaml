# The optional standalone Zenoh router (zenohd), included by compose.yaml (profiles router, all).
# A third machine can run it alone, from a checkout:
#   docker compose --project-directory . -f docker/compose.router.yaml up -d
# The tag matches the eclipse-zenoh 1.10.2 that the services use.
#
# The services do not need it: they are peers linked pair by pair. It gives Zenoh tools (a viewer,
# a controller, `bronchovo health`, another host's clients) one endpoint that is up whether or not
# a given service is: it dials every service of this compose project by name (one that does not
# run on this host is retried) and forwards between them and its clients, who dial
# tcp/<host>:7447 (BRONCHOVO_ROUTER_PUBLISH, 127.0.0.1:7447 by default). It is not part of the
# deploy/zenoh TLS and access-control model (the services would see the router's identity on
# what it forwards); with BRONCHOVO_ZENOH_PROTOCOL=tls its plain tcp dials are refused, so leave
# it out there or give it a config of its own. zenohd reads no environment for its endpoints, so
# they are flags; override the command in a compose.override.yaml to change them.
services:
  router:
    image: eclipse/zenoh:1.10.2
    profiles: [router, all]
    restart: unless-stopped
    user: "65534:65534" # nobody: zenohd needs no privileges for a port above 1024
    read_only: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    init: true
    logging:
      driver: json-file
      options: { max-size: 10m, max-file: "3" }
    environment:
      RUST_LOG: ${BRONCHOVO_ROUTER_LOG:-warn}
    # The image's entrypoint script re-splits its arguments through the shell; call zenohd directly.
    entrypoint: ["/zenohd"]
    command: ["--no-multicast-scouting", "--rest-http-port", "none", "-l", "tcp/0.0.0.0:7447",
              "-e", "tcp/source:7447", "-e", "tcp/detector:7448", "-e", "tcp/depth:7449",
              "-e", "tcp/vo:7450", "-e", "tcp/observer:7451", "-e", "tcp/recorder:7452"]
    ports:
      - "${BRONCHOVO_ROUTER_PUBLISH:-127.0.0.1:7447}:7447"
    healthcheck:
      # The image has no bronchovo CLI (and no curl): healthy while zenohd listens on 7447
      # (0x1D17, state 0A = LISTEN in the kernel's socket tables).
      test: ["CMD-SHELL", "grep -qi ':1D17 [0-9A-F:]* 0A ' /proc/net/tcp /proc/net/tcp6"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 10s
