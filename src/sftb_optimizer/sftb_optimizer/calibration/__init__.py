"""Calibration: fitting the plant's parameters to recorded trials."""
