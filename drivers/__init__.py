"""DAQ backends behind one contract (see :mod:`drivers.base`).

The control path never imports a backend; only the daemon, `simulate` and the
CLI wire one in through :func:`drivers.factory.open_backend`.
"""
