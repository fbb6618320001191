"""dash_jax: differentiable contact-implicit MPC of DASH, the Ducted Aerial Spring Hopper."""

from dash_jax.params import DashParams

__all__ = ["DashParams"]
__version__ = "0.1.0"
