# The six-UAV experiment as services: one simulated autopilot process (all vehicles), the
# radio medium and one agent per UAV, each started with the same CLI as on the command line.
#
#   docker compose up --build            # fly; Ctrl-C (or docker compose down) stops everything
#   docker compose logs -f uav-521       # an agent's structured log
#   docker compose exec medium uav-fault --control 127.0.0.1:47900 --sitl-control 172.28.0.10:5750 \
#       --key-file /keys/swarm.key cut 515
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
# Changing N (docs/launcher.md): per UAV add one uav-<ID> service (copy one, change --id, the
# --mavlink port 5760+10*i, --bind and ipv4_address), one --agent=<ID>=<IP>:47000 line on
# the medium and one entry in the sitl's --ids and --homes (same order as the mission's
# [[uavs]]; system IDs are 1..N when a UAV ID exceeds 255), and list the UAV in the mission.
# Addresses are fixed because the agent takes numeric addresses only (it never resolves names).

x-agent: &agent
  image: uav-swarm:latest
  depends_on:
    keygen: {condition: service_completed_successfully}
    sitl: {condition: service_started}
    medium: {condition: service_started}
  stop_signal: SIGTERM
  stop_grace_period: 5s
  volumes:
    - keys:/keys:ro

services:
  keygen:
    build: .
    image: uav-swarm:latest
    user: "0:0"  # the fresh volume belongs to root; the keys are handed to the image's user (uav, 10001)
    command:
      - python
      - -c
      - "import os; from mavkit.keyfile import generate_key_file as g; ks = ['/keys/swarm.key', '/keys/vehicle.key'];
        [g(k, 1) for k in ks if not os.path.exists(k)]; [os.chown(k, 10001, 10001) for k in ks]"
    volumes:
      - keys:/keys
    network_mode: none

  sitl:
    image: uav-swarm:latest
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
    volumes:
      - runs:/app/runs
      - keys:/keys:ro
    networks:
      swarm:
        ipv4_address: 172.28.0.10

  medium:
    image: uav-swarm:latest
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
      - --agent=514=172.28.0.20:47000
      - --agent=515=172.28.0.21:47000
      - --agent=516=172.28.0.22:47000
      - --agent=517=172.28.0.23:47000
      - --agent=520=172.28.0.24:47000
      - --agent=521=172.28.0.25:47000
    volumes:
      - keys:/keys:ro
    networks:
      swarm:
        ipv4_address: 172.28.0.11

  uav-514:
    <<: *agent
    command:
      - uav-agent
      - --id=514
      - --mavlink=tcp:172.28.0.10:5760
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=172.28.0.11:47100
      - --bind=172.28.0.20:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key
    networks:
      swarm:
        ipv4_address: 172.28.0.20

  uav-515:
    <<: *agent
    command:
      - uav-agent
      - --id=515
      - --mavlink=tcp:172.28.0.10:5770
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=172.28.0.11:47100
      - --bind=172.28.0.21:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key
    networks:
      swarm:
        ipv4_address: 172.28.0.21

  uav-516:
    <<: *agent
    command:
      - uav-agent
      - --id=516
      - --mavlink=tcp:172.28.0.10:5780
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=172.28.0.11:47100
      - --bind=172.28.0.22:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key
    networks:
      swarm:
        ipv4_address: 172.28.0.22

  uav-517:
    <<: *agent
    command:
      - uav-agent
      - --id=517
      - --mavlink=tcp:172.28.0.10:5790
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=172.28.0.11:47100
      - --bind=172.28.0.23:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key
    networks:
      swarm:
        ipv4_address: 172.28.0.23

  uav-520:
    <<: *agent
    command:
      - uav-agent
      - --id=520
      - --mavlink=tcp:172.28.0.10:5800
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=172.28.0.11:47100
      - --bind=172.28.0.24:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key
    networks:
      swarm:
        ipv4_address: 172.28.0.24

  uav-521:
    <<: *agent
    command:
      - uav-agent
      - --id=521
      - --mavlink=tcp:172.28.0.10:5810
      - --mission=/app/configs/experiment-6uav.toml
      - --peers=172.28.0.11:47100
      - --bind=172.28.0.25:47000
      - --status=127.0.0.1:47001
      - --key-file=/keys/swarm.key
      - --vehicle-key-file=/keys/vehicle.key
    networks:
      swarm:
        ipv4_address: 172.28.0.25

networks:
  swarm:
    internal: true  # no published ports, no way in from outside the deployment
    ipam:
      config:
        - subnet: 172.28.0.0/24

volumes:
  runs:
  keys:
