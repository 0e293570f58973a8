"""freesn_sim."""
