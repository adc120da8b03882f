"""Scripted pick-and-place expert on LIBERO privileged state, and demonstration recording."""
