"""Synthetic sites: IFC models, camera trajectories, photo-like renders, SfM inputs."""
