"""UAV swarm agent: the pure protocol core (heartbeat, fusion, detection, replacement,
recovery, mission, avoidance) and the asyncio daemon around it (transport, vehicle, daemon)."""
