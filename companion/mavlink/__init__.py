"""The vehicle link: MAVLink codec (no I/O), message translation, asyncio transports, backends."""
