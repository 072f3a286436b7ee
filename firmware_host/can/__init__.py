"""The truck's CAN side: the bus factory, CiA 402 logic, the drive master, the black box."""
