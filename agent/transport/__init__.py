"""The heartbeat transport: UDP sockets (broadcast, multicast, unicast) and batched reads."""
