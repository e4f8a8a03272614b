"""kneectl: control software of an adaptive knee exoskeleton (RBF adaptive backstepping)."""

from kneectl.numba_cache import configure as _configure_numba_cache

__version__ = "0.1.0"

_configure_numba_cache()  # before anything compiles: kneectl/numba_cache.py says why
