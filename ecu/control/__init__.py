"""Controllers of the ECU: the PI baseline and the integral sliding-mode controller."""
