"""Simulated UR10e controller and operator, served on the wire."""
