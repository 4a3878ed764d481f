"""Run reports: the sampled trajectory of a swarm, its summary metrics, data file and plots."""
