# The Skybridge stack: a zenohd router with authentication, the C172, drone and swarm bridges,
# the agent (flying the shipped policy, or training), the recorder, the MAVLink and XPC
# adapters and the live Foxglove server. docs/stack.md tells how to run it; tests/test_compose.py checks this file against
# the Compose specification and runs every service's command as a local process.
#
# Every service but the router runs exactly a local `skybridge ...` command line (the image's
# entrypoint is empty), as its own Zenoh identity (docker/zenoh/<identity>.json5, mounted
# read-only), and is healthy while the bus sees its liveliness token (`skybridge health`).
#
# Settings (environment variables, defaults after ':-'):
#   SKYBRIDGE_C172_COUNT   C172 instances on the bridge `c172`            (4)
#   SKYBRIDGE_DRONE_COUNT  drone instances                                (1)
#   SKYBRIDGE_SWARM_COUNT  swarm worlds (exp9)                            (1)
#   SKYBRIDGE_AGENT_MODE   fly (the shipped policy flies c172/0) or train (fly)
#   SKYBRIDGE_TRAIN_RUN    training's run folder, under runs/             (train)
#   SKYBRIDGE_RUNS         host folder for recordings and training runs   (../runs)
#   SKYBRIDGE_ZENOH_DIR    Zenoh configs and credentials                  (./zenoh)
#   SKYBRIDGE_MAVLINK_KEY  MAVLink 2 signing key file                     (./secrets/mavlink-signing.key)
#   SKYBRIDGE_ZENOH_PORT   host port of the router, on 127.0.0.1          (7447)
#   SKYBRIDGE_MAVLINK_PORT host port of the MAVLink adapter, UDP          (14550)
#   SKYBRIDGE_XPC_PORT     host port of the XPC adapter, UDP, 127.0.0.1   (49009)
#   SKYBRIDGE_FOXGLOVE_PORT host port of the live Foxglove server, 127.0.0.1 (8765)
#   SKYBRIDGE_UID/GID      uid and gid the image's user gets at build     (1000)
name: skybridge

x-skybridge: &skybridge
  image: skybridge:dev
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      UID: ${SKYBRIDGE_UID:-1000}
      GID: ${SKYBRIDGE_GID:-1000}
  init: true # signals reach the process, which finishes its work on SIGTERM
  restart: on-failure

# A probe every 10 s; during the first minute (the sims load, the agent imports PyTorch)
# every 2 s without counting failures. `skybridge health --timeout 5` fits the 10 s timeout.
x-health-timing: &health-timing
  interval: 10s
  timeout: 10s
  retries: 3
  start_period: 60s
  start_interval: 2s

x-after-router: &after-router
  router:
    condition: service_healthy

services:
  router:
    image: eclipse/zenoh:1.10.2 # zenohd of the eclipse-zenoh release the project uses
    init: true # zenohd has no SIGTERM handler: as PID 1 it would ignore the signal
    restart: on-failure
    # A relative path in router.json5 (the credentials dictionary) is relative to here.
    working_dir: /etc/skybridge/zenoh
    # The REST plugin (shipped in the image) on the container's loopback only, for the
    # healthcheck: it bypasses the router's ACL, so nothing outside the container reaches it.
    command: ["-c", "/etc/skybridge/zenoh/router.json5", "--rest-http-port", "127.0.0.1:8000"]
    volumes:
      - type: bind
        source: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}
        target: /etc/skybridge/zenoh
        read_only: true
    ports:
      - "127.0.0.1:${SKYBRIDGE_ZENOH_PORT:-7447}:7447/tcp"
    healthcheck:
      <<: *health-timing
      # The router's own admin space, through its REST API (busybox wget, in the alpine
      # image): it answers only once zenohd runs, and lists a TCP listener.
      test:
        - CMD-SHELL
        - wget -q -O - http://127.0.0.1:8000/@/local/router | grep -q '"locators":\["tcp/'

  bridge:
    <<: *skybridge
    command:
      - skybridge
      - bridge
      - --sim
      - c172
      - --count
      - ${SKYBRIDGE_C172_COUNT:-4}
      - --name
      - c172
      - --zenoh-config
      - /etc/skybridge/zenoh/bridge-c172.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-bridge-c172
        target: /etc/skybridge/zenoh/bridge-c172.json5
    depends_on: *after-router
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/c172/c172
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/bridge-c172.json5
        - --connect
        - tcp/router:7447

  bridge-drone:
    <<: *skybridge
    command:
      - skybridge
      - bridge
      - --sim
      - drone
      - --count
      - ${SKYBRIDGE_DRONE_COUNT:-1}
      - --name
      - drone
      - --zenoh-config
      - /etc/skybridge/zenoh/bridge-drone.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-bridge-drone
        target: /etc/skybridge/zenoh/bridge-drone.json5
    depends_on: *after-router
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/drone/drone
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/bridge-drone.json5
        - --connect
        - tcp/router:7447

  bridge-swarm:
    <<: *skybridge
    command:
      - skybridge
      - bridge
      - --sim
      - swarm:exp9
      - --count
      - ${SKYBRIDGE_SWARM_COUNT:-1}
      - --name
      - swarm
      - --zenoh-config
      - /etc/skybridge/zenoh/bridge-swarm.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-bridge-swarm
        target: /etc/skybridge/zenoh/bridge-swarm.json5
    depends_on: *after-router
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/swarm/swarm
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/bridge-swarm.json5
        - --connect
        - tcp/router:7447

  # Flies the shipped policy on c172/0 in real time (SKYBRIDGE_AGENT_MODE=fly), or trains PPO
  # on every C172 of the bridge into runs/$SKYBRIDGE_TRAIN_RUN (train). Both command lines
  # are complete here; `skybridge agent service` runs the one the variable names.
  agent:
    <<: *skybridge
    command:
      - skybridge
      - agent
      - service
      - >-
        --fly=--policy /app/agent/policies/c172.pt --bridge c172 --name agent
        --zenoh-config /etc/skybridge/zenoh/agent.json5 --connect tcp/router:7447
      - >-
        --train=--remote --algo ppo --num-envs ${SKYBRIDGE_C172_COUNT:-4}
        --run-dir /runs/${SKYBRIDGE_TRAIN_RUN:-train} --name agent
        --zenoh-config /etc/skybridge/zenoh/agent.json5 --connect tcp/router:7447
    environment:
      SKYBRIDGE_AGENT_MODE: ${SKYBRIDGE_AGENT_MODE:-fly}
    secrets:
      - source: zenoh-agent
        target: /etc/skybridge/zenoh/agent.json5
    volumes:
      - type: bind
        source: ${SKYBRIDGE_RUNS:-../runs}
        target: /runs
    # Training writes its checkpoint, policy and curves on SIGTERM.
    stop_grace_period: 60s
    depends_on:
      <<: *after-router
      bridge:
        condition: service_healthy
      recorder: # the recording starts before the first flight
        condition: service_healthy
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/agent/agent
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/agent.json5
        - --connect
        - tcp/router:7447

  # Every bus message into runs/record-<time>.mcap (a new file at each start).
  recorder:
    <<: *skybridge
    command:
      - skybridge
      - record
      - --output
      - /runs/
      - --zenoh-config
      - /etc/skybridge/zenoh/recorder.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-recorder
        target: /etc/skybridge/zenoh/recorder.json5
    volumes:
      - type: bind
        source: ${SKYBRIDGE_RUNS:-../runs}
        target: /runs
    # SIGTERM finishes the file (summary and index): measured 0.2 s after 194 000 messages
    # (58 MB); the margin covers a slow disk. A SIGKILL would leave it unfinished.
    stop_grace_period: 30s
    depends_on: *after-router
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/service/recorder/recorder
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/recorder.json5
        - --connect
        - tcp/router:7447

  # Every C172 as a MAVLink 2 vehicle, signed: the adapter waits on UDP 14550 for a ground
  # station (which sends first, signed with the same key) and streams back to it.
  mavlink:
    <<: *skybridge
    command:
      - skybridge
      - mavlink
      - --out
      - udpin:0.0.0.0:14550
      - --signing-key
      - /run/secrets/mavlink-signing-key
      - --zenoh-config
      - /etc/skybridge/zenoh/mavlink.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-mavlink
        target: /etc/skybridge/zenoh/mavlink.json5
      - source: mavlink-signing-key
        target: /run/secrets/mavlink-signing-key
    ports:
      - "${SKYBRIDGE_MAVLINK_PORT:-14550}:14550/udp"
    depends_on:
      <<: *after-router
      bridge:
        condition: service_healthy
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/service/mavlink/mavlink
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/mavlink.json5
        - --connect
        - tcp/router:7447

  # X-Plane Connect on UDP 49009 for the C172s of bridge c172. XPC's CTRL, POSI and SIMU move
  # the aircraft: the xpc identity may put controls, pause and place them, never step, reset
  # or retarget (docs/security.md); XPC having no authentication, the port is published on
  # the host's loopback only.
  xpc:
    <<: *skybridge
    command:
      - skybridge
      - xpc
      - --host
      - 0.0.0.0
      - --port
      - "49009"
      - --bridge
      - c172
      - --zenoh-config
      - /etc/skybridge/zenoh/xpc.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-xpc
        target: /etc/skybridge/zenoh/xpc.json5
    ports:
      - "127.0.0.1:${SKYBRIDGE_XPC_PORT:-49009}:49009/udp"
    depends_on:
      <<: *after-router
      bridge:
        condition: service_healthy
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/service/xpc/xpc
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/xpc.json5
        - --connect
        - tcp/router:7447

  # The bus live in Foxglove (Open connection > Foxglove WebSocket > ws://localhost:8765): every
  # bus channel and the derived Map / 3D / Log channels, read only (the foxglove identity). The
  # WebSocket has no authentication: the port is published on the host's loopback only.
  foxglove:
    <<: *skybridge
    command:
      - skybridge
      - foxglove
      - --host
      - 0.0.0.0
      - --port
      - "8765"
      - --zenoh-config
      - /etc/skybridge/zenoh/foxglove.json5
      - --connect
      - tcp/router:7447
    secrets:
      - source: zenoh-foxglove
        target: /etc/skybridge/zenoh/foxglove.json5
    ports:
      - "127.0.0.1:${SKYBRIDGE_FOXGLOVE_PORT:-8765}:8765/tcp"
    depends_on: *after-router
    healthcheck:
      <<: *health-timing
      test:
        - CMD
        - skybridge
        - health
        - --token
        - skybridge/service/foxglove/foxglove
        - --timeout
        - "5"
        - --zenoh-config
        - /etc/skybridge/zenoh/foxglove.json5
        - --connect
        - tcp/router:7447

# Each client container gets only its own identity's config (with its password).
secrets:
  zenoh-bridge-c172:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/bridge-c172.json5
  zenoh-bridge-drone:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/bridge-drone.json5
  zenoh-bridge-swarm:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/bridge-swarm.json5
  zenoh-agent:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/agent.json5
  zenoh-recorder:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/recorder.json5
  zenoh-mavlink:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/mavlink.json5
  zenoh-xpc:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/xpc.json5
  zenoh-foxglove:
    file: ${SKYBRIDGE_ZENOH_DIR:-./zenoh}/foxglove.json5
  mavlink-signing-key:
    file: ${SKYBRIDGE_MAVLINK_KEY:-./secrets/mavlink-signing.key}
