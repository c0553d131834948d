"""The paper's four control layers: force (eq. 1-10), filter (eq. 11), path (eq. 12-27), feedback (eq. 28).

Each layer is pure: explicit inputs, explicit state, explicit ``dt``, no I/O.
"""
