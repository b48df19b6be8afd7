"""Sumo-ant environments: the PettingZoo form (sumo_ant_v0) and the batched form (vector)."""
