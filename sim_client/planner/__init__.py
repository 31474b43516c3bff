"""A sampling planner in the loop: a Frenet lattice scored through the server, driven in SUMO."""
