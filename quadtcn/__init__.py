"""quadtcn: multi-step quadrotor motion prediction in JAX."""

__version__ = "0.2.0"

from .saving import load as load
