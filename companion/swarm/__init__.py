"""The swarm bus: topics, a versioned JSON codec, and the aiomqtt client with reconnect."""
