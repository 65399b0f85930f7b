"""emass.sim_backend"""
