"""freesn_coordinator."""
