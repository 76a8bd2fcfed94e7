"""The agent shell's errors: every one is an AgentError, so a caller can catch them all."""
from __future__ import annotations


class AgentError(Exception):
    """Root of the errors the agent's shell raises (the core's are ``agent.protocol.errors``)."""
