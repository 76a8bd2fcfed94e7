# The six-UAV experiment as services: one simulated autopilot process (all vehicles), the
# radio medium and one agent per UAV, each started with the same CLI as on the command line.
#
#   docker compose up --build            # fly; Ctrl-C (or docker compose down) stops everything
#   docker compose logs -f uav-521       # an agent's structured log
#   docker compose exec medium uav-fault --control 127.0.0.1:47900 --sitl-control sitl:5750 \
#       --key-file /keys/swarm.key cut 515
#   mavproxy.py --master=tcp:127.0.0.1:5760 --master=tcp:127.0.0.1:5770   # a GCS on the host
#
# Under Podman, without a registry or an index: .ci/compose-podman (docs/launcher.md).
#
# Keys on by default (docs/security.md): the one-shot keygen service writes a swarm key and
# a vehicle signing key into the named volume "keys" once per deployment (docker compose
# down -v makes new ones next time); every agent authenticates its heartbeats with the
# swarm key and signs its vehicle link with the vehicle key, the sitl refuses unsigned
# MAVLink, and the sitl's and the medium's control interfaces refuse requests without the
# swarm key's tag. Control ports are not published: the swarm network is internal, so
# they are reached only from inside it (docker compose exec, as above). To use a key of
# your own instead, put it in the volume, or mount it as a secret and pass
# --key-file=/run/secrets/<name> to every agent and --control-key to sitl and medium.
#
# A ground station: the sitl also sits on the "gcs" network and publishes each vehicle's
# MAVLink TCP port (5760 + 10*i, as ArduPilot SITL) on the host's 127.0.0.1 only. Telemetry
# is signed with the vehicle key; commands from a GCS without that key are refused.
#
# Names, not addresses: every part finds the others by service name (--peers=medium:47100,
# --mavlink=tcp:sitl:5760, the medium's --agent=514=uav-514:47000), looked up at start, so the
# networks take whatever subnet the engine gives them.
#
# Changing N (docs/launcher.md): per UAV add one uav-<ID> service (copy one, change --id and
# the --mavlink port 5760+10*i), one --agent=<ID>=uav-<ID>:47000 line on the medium, one
# published port on the sitl and one entry in the sitl's --ids and --homes (same order as
# the mission's [[uavs]]; system IDs are 1..N when a UAV ID exceeds 255), and list the UAV
# in the mission.

x-image: &image
  image: uav-swarm:latest
  pull_policy: never  # built by the keygen service's build:, never asked of a registry

x-health: &health
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 20s

x-agent: &agent
  <<: *image
  depends_on:
    keygen: {condition: service_completed_successfully}
    sitl: {condition: service_healthy}
    medium: {condition: service_healthy}
  healthcheck:
    <<: *health
    test: ["CMD", "uav-health", "udp:127.0.0.1:47001"]
  stop_signal: SIGTERM
  stop_grace_period: 5s
  volumes:
    - keys:/keys:ro
  networks:
    - swarm

services:
  keygen:
    build:
      context: .
      args:
        BASE: ${UAV_BASE_IMAGE:-python:3.11-slim}
    image: uav-swarm:latest
    pull_policy: build
    user: "0:0"  # the fresh volume belongs to root; the keys are handed to the image's user (uav, 10001)
    command:
      - python
      - -c
      - "import os; from mavkit.keyfile import generate_key_file as g; ks = ['/keys/swarm.key', '/keys/vehicle.key'];
        [g(k, 1) for k in ks if not os.path.exists(k)]; [os.chown(k, 10001, 10001) for k in ks]"
    healthcheck:
      disable: true
    volumes:
      - keys:/keys
    network_mode: none

  sitl:
    <<: *image
    depends_on:
      keygen: {condition: service_completed_successfully}
    command:
      - uav-sitl
      - --ids=1,2,3,4,5,6
      - --homes=-100,-80;-60,-80;-20,-80;20,-80;60,-80;100,-80
      - --origin=1.2966,103.7764,0.0
      - --bind=0.0.0.0
      - --base-port=5760
      - --no-udp
      - --control=0.0.0.0:5750
      - --control-key=/keys/swarm.key
      - --signing-key=/keys/vehicle.key
      - --boot-delay=1
      - --param=LAND_SPEED=150
      - --tlog-dir=/app/runs/tlogs
    healthcheck:
      <<: *health
      test: ["CMD", "uav-health", "tcp:127.0.0.1:5750"]
    ports:  # each vehicle's MAVLink for a ground station, on the host's loopback only
      - "127.0.0.1:5760:5760/tcp"
      - "127.0.0.1:5770:5770/tcp"
      - "127.0.0.1:5780:5780/tcp"
      - "127.0.0.1:5790:5790/tcp"
      - "127.0.0.1:5800:5800/tcp"
      - "127.0.0.1:5810:5810/tcp"
    volumes:
      - runs:/app/runs
      - keys:/keys:ro
    networks:
      - swarm
      - gcs

  medium:
    <<: *image
    depends_on:
      keygen: {condition: service_completed_successfully}
      sitl: {condition: service_started}
    command:
      - python
      - -m
      - launcher.medium
      - --listen=0.0.0.0:47100
      - --control=0.0.0.0:47900
      - --control-key=/keys/swarm.key
      - --latency=0.02
      - --jitter=0.01
      - --seed=6
      - --agent=514=uav-514:47000
      - --agent=515=uav-515:47000
      - --agent=516=uav-516:47000
      - --agent=517=uav-517:47000
      - --agent=520=uav-520:47000
      - --agent=521=uav-521:47000
    healthcheck:
      <<: *health
      test: ["CMD", "uav-health", "tcp:127.0.0.1:47900"]
    volumes:
      - keys:/keys:ro
    networks:
      - swarm

  uav-514:
    <<: *agent
    command:
      - uav-agent
      - --id=514
      - --mavlink=tcp:sitl:5760
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=medium:47100
      - --bind=0.0.0.0:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key

  uav-515:
    <<: *agent
    command:
      - uav-agent
      - --id=515
      - --mavlink=tcp:sitl:5770
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=medium:47100
      - --bind=0.0.0.0:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key

  uav-516:
    <<: *agent
    command:
      - uav-agent
      - --id=516
      - --mavlink=tcp:sitl:5780
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=medium:47100
      - --bind=0.0.0.0:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key

  uav-517:
    <<: *agent
    command:
      - uav-agent
      - --id=517
      - --mavlink=tcp:sitl:5790
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=medium:47100
      - --bind=0.0.0.0:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key

  uav-520:
    <<: *agent
    command:
      - uav-agent
      - --id=520
      - --mavlink=tcp:sitl:5800
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=medium:47100
      - --bind=0.0.0.0:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key

  uav-521:
    <<: *agent
    command:
      - uav-agent
      - --id=521
      - --mavlink=tcp:sitl:5810
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=medium:47100
      - --bind=0.0.0.0:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key

networks:
  swarm:
    internal: true  # the heartbeats and the control interfaces: no way in from outside the deployment
  gcs: {}  # the sitl's published MAVLink ports only

volumes:
  runs:
  keys:
