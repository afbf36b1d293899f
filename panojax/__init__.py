"""panojax: monocular 360-degree depth estimation (PanoDepth) in JAX/Flax."""

from panojax import xla_defaults as _xla_defaults

__version__ = "0.1.0"

_xla_defaults.apply()
_xla_defaults.keep_freed_memory()
