"""bimlabel core: pure functions from BIM, poses and photos to labels (numpy in, numpy out)."""

__version__ = "0.1.0"
