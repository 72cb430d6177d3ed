"""sftb_sim: see docs/design.md in the repository."""
