"""The real-time control loop, in this process or in a process of its own."""
