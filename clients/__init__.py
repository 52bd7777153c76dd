"""Drone-side sensor publisher and AR-side pose client."""
