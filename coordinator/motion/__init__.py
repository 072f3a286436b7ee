"""Motion: ruckig planning to cable-space trajectories, running a move, jog leases."""
