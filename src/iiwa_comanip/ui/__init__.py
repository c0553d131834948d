"""Operator interface: HTTP API, tablet page, projector page (served away from the control loop)."""
