"""sftb_optimizer: see docs/design.md in the repository."""
