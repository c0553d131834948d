"""Simulation: plant (platform + arms + part), operator models, the paper's experiment."""
