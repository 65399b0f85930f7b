"""Physics of the E-MASS mechanism (paper eqs. 1-13)."""
