"""Data shipped with the agent (sensor install table)."""
