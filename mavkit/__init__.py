"""MAVLink-side pieces the agent and the simulated autopilot both use; imports neither."""
