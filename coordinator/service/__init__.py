"""`rdcr-coordinator`: the operator request service and its link to the trucks."""
