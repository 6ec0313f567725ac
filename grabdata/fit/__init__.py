"""Fitting: rigid objects from their markers, and MoSh-style hand/body fits."""
