"""MCAP recording of every tick, off the servo thread (DESIGN.md sections 3 and 5)."""
