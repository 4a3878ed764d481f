"""Swarm security: Ed25519 keys, signed bus envelopes with replay rejection, broker credentials."""
