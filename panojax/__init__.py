"""panojax: monocular 360-degree depth estimation (PanoDepth) in JAX/Flax.

Importing it changes nothing in the process; `panojax.cpu_setup.apply()` is the opt-in for
XLA:CPU's process settings (the bin/ entry points call it).
"""

__version__ = "0.1.0"
