"""The simulated rig: the plant from :mod:`pendctl.model` behind simulated sensors."""
