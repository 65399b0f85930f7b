"""emass.analysis: offline comparison of bench logs with the simulation, model identification, reports.

* :mod:`.runlog` - a run cut out of a bench log, on the device clock (one-pass reader);
* :mod:`.resim` - the logged coil currents replayed through the physics (open loop, or re-anchored at the
  measured gate edges), with the gates' and the IMU's view of the replay;
* :mod:`.compare` - gate edges aligned per gate and direction, metrics (gate timing, final angles, settle,
  CoG, tilt);
* :mod:`.fit` - least-squares identification with confidence intervals and held-out validation, fitted
  config TOML;
* :mod:`.report` - metrics.json, report.html with plots, analysis.rrd;
* :mod:`.summary` - the run catalogue across runs (pandas);
* :mod:`.synth` - synthetic long logs for benchmarks;
* :mod:`.cli` - ``emass analyze``, ``emass fit``, ``emass summary``.
"""
