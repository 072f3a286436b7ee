"""Where the pole tops are: ground points, GPS, point design, the guided session, alignment."""
