"""E-MASS Bench: software around the electromagnetic CoG-shifting mechanism (Kondratiuk et al.).

The product lives in one folder per part, mapped into this namespace:
``emass.protocol`` (protocol/), ``emass.sim_backend`` (sim_backend/), ``emass.bench`` (bench/),
``emass.analysis`` (analysis/).
"""

__version__ = "0.1.0"
