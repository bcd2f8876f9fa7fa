"""Gestures: landmark sources, the LSTM gesture classifier, point-at target estimation.

Importing this package does not import torch; :mod:`cellctl.gestures.model` and the modules that
train or run the classifier do. See ``cellctl/gestures/README.md``.
"""
