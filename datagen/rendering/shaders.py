"""pyrender's shaders, patched: the text of the lit pass's fragment shader and the program cache that compiles it.

`patched_shader_dir` copies pyrender's shader folder with four edits to `mesh.frag`: one bilinear shadow lookup
instead of 3 x 3, the light counts compiled in (`program_cache_class` passes them as defines), a second output (each
pixel's object code, for the visible mask) and, for filmic tone mapping, the tone curve before pyrender's gamma.
Each edit checks that pyrender's text is there once, so a pyrender update fails loudly instead of rendering wrong.
"""

from __future__ import annotations

import functools
import shutil
import tempfile
from pathlib import Path
from types import ModuleType

from datagen.rendering.backend import RenderBackendError

# Narkowicz's fit of the ACES filmic curve on linear radiance: a toe, a linear middle and a soft shoulder that reaches
# white at about 7x the radiance that plain clipping maps to white. pyrender's own gamma (1/2.2) follows it.
_FILMIC_SHADER_LINE = (
    "    color.xyz = clamp((color.xyz * (2.51 * color.xyz + 0.03)) / "
    "(color.xyz * (2.43 * color.xyz + 0.59) + 0.14), 0.0, 1.0);\n"
)
_PYRENDER_OUTPUT_LINE = "    frag_color = clamp(vec4(pow(color.xyz, vec3(1.0/2.2)), color.a * base_color.a), 0.0, 1.0);"
# pyrender filters each shadow lookup with 3 x 3 bilinear lookups (36 depth fetches per light per pixel): 3x the cost
# of the whole lit pass under llvmpipe. One bilinear lookup (4 fetches) keeps the edge soft at a fraction of it.
_PYRENDER_SHADOW_LOOKUP = "float shadow = PCF(shadow_map, textureSize(shadow_map, 0), light_coords.xy, compare);"
_CHEAP_SHADOW_LOOKUP = (
    "float shadow = texture2DShadowLerp(shadow_map, textureSize(shadow_map, 0), light_coords.xy, compare);"
)
# pyrender's shader loops over its light arrays up to counts passed as uniforms. With the counts compiled in instead
# (one program per count, `program_cache_class`) the loops unroll and the array indices are constants: the lit pass
# costs 1.6x less under llvmpipe (6 objects, 3 lights, 640 x 480: 155 vs 251 ms).
_LIGHT_LOOPS = tuple(
    (f"i < n_{kind}_lights", f"i < N_{kind.upper()}_LIGHTS") for kind in ("directional", "spot", "point")
)
# The lit pass also writes each pixel's object code (`object_codes` of datagen.rendering.renderer's label renderer)
# into a second color attachment, so the visible mask comes with the color image instead of from another pass over
# every mesh.
_PYRENDER_OUTPUT_DECLARATION = "out vec4 frag_color;"
_CODE_OUTPUT_DECLARATION = (
    "layout(location = 0) out vec4 frag_color;\nlayout(location = 1) out vec4 frag_code;\nuniform vec3 object_code;"
)
_CODE_OUTPUT_LINE = "    frag_code = vec4(object_code, 1.0);\n"


@functools.cache
def program_cache_class(pyrender: ModuleType) -> type:
    """pyrender's ShaderProgramCache, compiling the scene's light counts into the lit shader (see _LIGHT_LOOPS)."""

    class _LightCountProgramCache(pyrender.shader_program.ShaderProgramCache):
        light_counts = (0, 0, 0)  # directional, spot and point lights of the scene being drawn

        def get_program(
            self,
            vertex_shader: str,
            fragment_shader: str,
            geometry_shader: str | None = None,
            defines: dict | None = None,
        ) -> object:
            if fragment_shader == "mesh.frag":
                names = ("N_DIRECTIONAL_LIGHTS", "N_SPOT_LIGHTS", "N_POINT_LIGHTS")
                defines = {**(defines or {}), **dict(zip(names, self.light_counts, strict=True))}
            return super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)

    return _LightCountProgramCache


def patched_shader_dir(pyrender: ModuleType, tone_mapping: str) -> Path:
    """pyrender's shaders copied with a cheaper shadow lookup, compiled-in light counts, the object-code output and,
    for 'filmic', the tone curve; the caller deletes the folder."""
    source = Path(pyrender.__file__).parent / "shaders"
    text = (source / "mesh.frag").read_text()
    tone_curve = _FILMIC_SHADER_LINE if tone_mapping == "filmic" else ""
    replacements = [
        (_PYRENDER_SHADOW_LOOKUP, _CHEAP_SHADOW_LOOKUP),
        *_LIGHT_LOOPS,
        (_PYRENDER_OUTPUT_DECLARATION, _CODE_OUTPUT_DECLARATION),
        (_PYRENDER_OUTPUT_LINE, _CODE_OUTPUT_LINE + tone_curve + _PYRENDER_OUTPUT_LINE),
    ]
    for old, new in replacements:
        if text.count(old) != 1:
            raise RenderBackendError(
                f"{source / 'mesh.frag'} is not the shader this renderer patches (pyrender changed)"
            )
        text = text.replace(old, new)
    target = Path(tempfile.mkdtemp(prefix="datagen-shaders-"))
    shutil.copytree(source, target, dirs_exist_ok=True)
    (target / "mesh.frag").write_text(text)
    return target
