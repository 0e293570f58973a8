"""freesn_agent."""
