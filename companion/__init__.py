"""iapf-swarm companion: IAPF formation control for one vehicle over MAVLink and MQTT."""

__version__ = "0.1.0"
