"""Advantech PCL-812PG at register level: /dev/port or a serial bridge (see docs/hardware.md)."""
