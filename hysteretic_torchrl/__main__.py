"""``python -m hysteretic_torchrl`` runs the command line."""

from hysteretic_torchrl.cli import run

run()
