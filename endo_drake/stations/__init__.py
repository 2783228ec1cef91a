"""Stations: the simulated scene (sim.MakeSimStation) and, later, the hardware station."""
