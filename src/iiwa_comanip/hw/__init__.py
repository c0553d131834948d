"""Hardware I/O behind small interfaces, each with a real and a fake backend side by side."""
