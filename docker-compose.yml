# The six-UAV experiment as services: one simulated autopilot process (all vehicles), the
# radio medium and one agent per UAV, each started with the same CLI as on the command line.
#
#   docker compose up --build            # fly; Ctrl-C (or docker compose down) stops everything
#   uav-fault cut 515                    # from the host: medium control 47900 and sitl 5750 are published
#   docker compose logs -f uav-521       # an agent's structured log
#
# Changing N (docs/launcher.md): per UAV add one uav-<ID> service (copy one, change --id, the
# --mavlink port 5760+10*i, --bind and ipv4_address), one --agent=<ID>=<IP>:47000 line on
# the medium and one entry in the sitl's --ids and --homes (same order as the mission's
# [[uavs]]; system IDs are 1..N when a UAV ID exceeds 255), and list the UAV in the mission.
# Addresses are fixed because the agent takes numeric addresses only (it never resolves names).

x-agent: &agent
  image: uav-swarm:latest
  depends_on: [sitl, medium]
  stop_signal: SIGTERM
  stop_grace_period: 5s

services:
  sitl:
    build: .
    image: uav-swarm:latest
    command:
      - uav-sitl
      - --ids=1,2,3,4,5,6
      - --homes=-100,-80;-60,-80;-20,-80;20,-80;60,-80;100,-80
      - --origin=1.2966,103.7764,0.0
      - --bind=0.0.0.0
      - --base-port=5760
      - --no-udp
      - --control=0.0.0.0:5750
      - --boot-delay=1
      - --param=LAND_SPEED=150
      - --tlog-dir=/app/runs/tlogs
    ports:
      - "127.0.0.1:5750:5750"
    volumes:
      - runs:/app/runs
    networks:
      swarm:
        ipv4_address: 172.28.0.10

  medium:
    image: uav-swarm:latest
    depends_on: [sitl]
    command:
      - python
      - -m
      - launcher.medium
      - --listen=0.0.0.0:47100
      - --control=0.0.0.0:47900
      - --latency=0.02
      - --jitter=0.01
      - --seed=6
      - --agent=514=172.28.0.20:47000
      - --agent=515=172.28.0.21:47000
      - --agent=516=172.28.0.22:47000
      - --agent=517=172.28.0.23:47000
      - --agent=520=172.28.0.24:47000
      - --agent=521=172.28.0.25:47000
    ports:
      - "127.0.0.1:47900:47900"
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
    networks:
      swarm:
        ipv4_address: 172.28.0.25

networks:
  swarm:
    ipam:
      config:
        - subnet: 172.28.0.0/24

volumes:
  runs:
