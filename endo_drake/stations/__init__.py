"""Stations: the simulated scene (sim.MakeSimStation, ideal.MakeIdealStation) and the hardware
station (hardware.MakeHardwareStation: the same ports over LCM and the camera), with the
robot link's messages (link), a simulated robot driver (sim_driver) and recorded sessions
(session)."""
