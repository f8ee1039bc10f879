"""Robot side of the fleet: the pure robot core and the Zenoh agent process around it."""
