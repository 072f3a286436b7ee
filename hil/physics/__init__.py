"""The physical world: the platform on its cables, the tether's load, measurements on the truth."""
