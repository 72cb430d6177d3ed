"""sftb_controller: see docs/design.md in the repository."""
