"""Calibration of tool mass and centre of mass from joint torques."""
