"""Observers: disturbance observers (DOB, DFOB, WOB) and their discretisations."""
