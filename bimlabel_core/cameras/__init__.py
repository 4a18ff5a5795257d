"""Cameras and poses: lens models, COLMAP reconstructions, registration of the SfM frame to the BIM frame."""
