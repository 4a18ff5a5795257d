"""Renderers: element-index and depth buffers per photo, backends chosen by name."""

BACKENDS = {
    "numba": "bimlabel_core.render.numba_zbuffer:NumbaRenderer",
    "opengl": "bimlabel_core.render.opengl:OpenGLRenderer",
    "reference": "bimlabel_core.render.reference:ReferenceRenderer",
}
"""Backend name -> module:class, imported only when chosen (render.base.get_renderer). Here, not in
render.base, so that checking a name (the site file, the command line) imports nothing heavy."""
