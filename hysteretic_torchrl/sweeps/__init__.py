"""Sweeps: an experiment over a grid of its config's fields (``hysteretic-torchrl sweep``)."""
