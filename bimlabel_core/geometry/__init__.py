"""Frames and transforms shared by every stage: similarities between SfM and BIM frames."""
