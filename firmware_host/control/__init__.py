"""One winch per cycle: executor, control loop, guards, setpoint sources, drum model."""
