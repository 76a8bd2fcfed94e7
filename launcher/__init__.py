"""Swarm launcher: virtual-time swarm, real-mode bring-up, radio medium, faults and reports."""
