"""Simulated environments and their scripted experts: robosuite tasks, LIBERO, perturbations."""
