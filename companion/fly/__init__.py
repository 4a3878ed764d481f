"""Flying one vehicle of the swarm: frames, world state, phases, control loop, logs."""
