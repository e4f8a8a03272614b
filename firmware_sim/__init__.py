"""firmware_sim: a simulated maxon EPOS4 drive (CiA 402, CST), a CiA 406 angle sensor and the
leg they move, as one process on a CAN bus (docs/firmware_sim.md)."""

import kneectl  # noqa: F401  (numba's cache directory: kneectl/numba_cache.py)

__version__ = "0.1.0"
