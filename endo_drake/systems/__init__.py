"""The controller's stages as Drake LeafSystems, thin wrappers over the pure modules.

camera_source (frames in, modelled latency) -> segmenter -> localizer (+ stereo) -> estimator
(tip EKFs) -> supervisor (zones, modes, instructions) -> servo (tip velocity, roll, mode); oracle
replaces the vision stages with the simulator's ground truth; recorder logs a run.
`endo_drake.diagram` wires them.
"""
