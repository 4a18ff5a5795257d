"""Renderers: element-index and depth buffers per photo, backends chosen by name."""
