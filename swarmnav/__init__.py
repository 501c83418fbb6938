"""swarmnav: multi-UAV navigation policies from training to flight.

The layers live in the repository's top-level folders and are imported as
``swarmnav.runtime``, ``swarmnav.bridge``, ``swarmnav.sim_hil``, ``swarmnav.train``
and ``swarmnav.export`` (imports point down only: see docs/ARCHITECTURE.md).
"""

__version__ = "0.1.0"
