"""Simulation and rendering: example objects, mesh cleanup, the renderers, the recording scene, the robot's reach."""
