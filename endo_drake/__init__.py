"""endo-drake: autonomous robotic endoscope control as one Drake systems-framework diagram.

The pure modules (kinematics, servo, kinematic_sim, scenario) have no Drake dependency beyond
pydrake's YAML loader for scenarios.
"""

__version__ = "0.1.0"
