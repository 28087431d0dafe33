"""Simulator: scenes, PyBullet world, drone motion, Gymnasium envs and metrics."""
