"""Runtime: fixed-rate loop, controller, safety supervisor, config, daemon, recorder."""
