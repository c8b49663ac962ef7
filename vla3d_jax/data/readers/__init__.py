"""Readers that turn real recordings (MCAP, LeRobot, RLDS) into our episode schema."""
