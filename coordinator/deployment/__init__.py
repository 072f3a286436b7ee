"""Where to park the trucks so the workspace covers the search area."""
