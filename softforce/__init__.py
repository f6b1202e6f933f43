"""softforce: differentiable simulation and data-driven force control of a UR10 pressing a sponge."""

__version__ = "0.1.0"
