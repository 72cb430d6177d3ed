"""Closed-loop analysis of the deployed and continuous loops (pure): poles, frequency
responses, the sensitivity functions and the margins; the controller, the optimizer and the
CLIs all judge gains with these."""
