"""The root of the truck side's errors: every exception class of ``firmware_host`` derives from ``TruckError``.

Each also keeps the built-in base it had (``ValueError`` for invalid input, ``RuntimeError`` for an
operation that failed), so ``except ValueError`` and ``except RuntimeError`` catch what they did; a caller
that handles every truck-side error at once catches ``TruckError``. This module imports nothing: the wire
contract, which the coordinator imports too, uses it.
"""

from __future__ import annotations


class TruckError(Exception):
    """Base of every error the truck side raises."""
