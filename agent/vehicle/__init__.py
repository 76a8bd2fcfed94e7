"""The vehicle link: MAVLink over UDP, TCP or serial, through pymavlink's codec.

- ``connection``: the connection strings (``udpin:HOST:PORT``, ``tcp:``, ``DEVICE,BAUD`` ...);
- ``links``: the byte transports on the event loop;
- ``messages``: the MAVLink dialect and the constants of what is sent and read;
- ``procedure``: sequences of waits that a sans-IO owner resumes as time passes;
- ``state``: the vehicle as the agent knows it and what to send it next (sans-IO);
- ``driver``: the asyncio driver that joins a link, the codec and the state.
"""
