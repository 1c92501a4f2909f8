"""Imitation learning of the frozen base: LeRobot's diffusion policy trained from an in-memory dataset."""
