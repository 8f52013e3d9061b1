"""pendctl: real-time controller for a pneumatically driven inverted pendulum."""

__version__ = "0.1.0"
