"""Flight of the S500 carrying E-MASS: the three-rotor trim against the CoG shift (``trim``) and a flight
model on RotorPy (``model``), behind ``emass flight``."""
