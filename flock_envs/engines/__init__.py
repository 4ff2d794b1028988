"""Other physics engines to fly the swarm in (optional extras, imported lazily)."""
