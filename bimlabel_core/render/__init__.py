"""Renderers: element-index and depth buffers per photo, backends chosen by name."""

from bimlabel_core.config.site import RENDER_BACKENDS

_CLASSES = {
    "numba": "bimlabel_core.render.numba_zbuffer:NumbaRenderer",
    "opengl": "bimlabel_core.render.opengl:OpenGLRenderer",
    "reference": "bimlabel_core.render.reference:ReferenceRenderer",
}
BACKENDS = {name: _CLASSES[name] for name in RENDER_BACKENDS}
"""Backend name -> module:class, imported only when chosen (render.base.get_renderer), so that checking a
name imports nothing heavy."""
