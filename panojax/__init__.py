"""panojax: monocular 360-degree depth estimation (PanoDepth) in JAX/Flax."""

__version__ = "0.1.0"
