"""``rdcr-agent`` on emulated drives: ``python -m hil.agent --config TRUCK.toml [rdcr-agent flags]``.

The truck service itself (``firmware_host.service.main``), with an in-process HIL world behind the
truck file's bus (``hil.world.start_hil_for``): the same agent, its drives emulated. Used for local
trials and by the tests; a truck computer runs ``rdcr-agent``, which never imports the HIL.
"""

from __future__ import annotations

from firmware_host.service import main as agent_main
from hil.world import start_hil_for


def main(argv: list[str] | None = None) -> None:
    """Run ``rdcr-agent`` with ``argv`` on emulated drives."""
    agent_main(argv, hardware=start_hil_for)


if __name__ == "__main__":
    main()
