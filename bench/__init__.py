"""emass.bench"""
