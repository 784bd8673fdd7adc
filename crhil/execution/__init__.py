"""Execution: the fixed-rate control loop and what it wires together."""
