"""The BIM model: IFC files opened and triangulated, IFC classes mapped to label categories, the model cache."""
