"""omni_server: a real-time haptic rendering server for the PHANToM OMNI / Geomagic Touch."""

__version__ = "0.1.0"
