"""The cell process: the control loop in a process of its own, and how the server reaches it."""
