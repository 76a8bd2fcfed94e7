"""The sans-IO protocol core: pure, deterministic, fed with (now, event). No sockets, clocks or files."""
