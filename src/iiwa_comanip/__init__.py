"""iiwa-comanip: path-driven dual-arm mobile co-manipulation controller.

The method is Ibarguren & Daelman, "Path-Driven Mobile Co-Manipulation
Architecture for Large Part Transportation in Industrial Settings",
Sensors 21(19):6620, 2021. See ``docs/architecture.md`` for the map from the
paper's equations to modules.
"""

__version__ = "0.1.0"
