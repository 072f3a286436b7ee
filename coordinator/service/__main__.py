"""``python -m coordinator.service``: the ``rdcr-coordinator`` service."""

from coordinator.service.main import main

main()
