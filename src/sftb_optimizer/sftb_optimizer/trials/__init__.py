"""Pure decisions about live trials: requests, names, bounds and verdicts."""
