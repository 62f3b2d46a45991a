"""Zenoh transport: every tick published, remote commands, liveliness and info (DESIGN.md section 5)."""
