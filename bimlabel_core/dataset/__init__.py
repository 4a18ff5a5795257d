"""The dataset of a site: train/val/test splits, photo placement, the COCO files and their summary."""
