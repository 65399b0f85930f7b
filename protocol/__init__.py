"""emass.protocol"""
