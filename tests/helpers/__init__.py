"""Shared test helpers: waiting on conditions, the example files, trucks, coordinators and HIL fleets."""
