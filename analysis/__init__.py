"""emass.analysis"""
