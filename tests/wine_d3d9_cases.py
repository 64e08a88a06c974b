"""Expected colours transcribed from Wine's Direct3D 9 conformance tests (plain data, no logic).

Source
------
* Repository: ``wine-mirror/wine`` (GitHub mirror of the Wine project)
* File: ``dlls/d3d9/tests/visual.c``
* Version read: commit ``2d5d34951bf40bbdc6076c1d6e329adc9f36c058`` (the version the code index
  lists for this path; 1,320,010 characters; uses ``%#lx`` format strings, ``malloc``/``free``
  and ``#include "utils.h"``, i.e. a recent tree). An older stored version,
  commit ``009765bb630916a74295f165827833d4aa11a316``, was also read for comparison: its
  ``lighting_test`` data are identical, and its ``test_specular_lighting`` has only the first
  8 cases of ``SPECULAR_TESTS`` below (no ``expected_*_0`` tables, no cases 8-14).
* Functions: ``lighting_test``, ``test_specular_lighting``, ``test_color_vertex``; helpers
  ``color_match``, ``getPixelColor``, ``create_device`` (same file).

Conventions used in this module
-------------------------------
* D3DCOLOR values are kept as the hex ints of the source, 0xAARRGGBB.
* ``getPixelColor`` masks the read-back pixel with ``& 0x00ffffff``, so every expected colour
  compared with it has alpha byte 00; alpha is never compared.
* ``color_match(c1, c2, max_diff)`` compares each of the 4 bytes with ``|a - b| <= max_diff``
  (alpha is 0 on both sides after the mask). Tests that use ``==`` are tolerance 0.
* D3DMATRIX literals are written row by row exactly as in the C initialiser
  (``_11 _12 _13 _14`` / ``_21 ...``). Direct3D uses row vectors: ``v' = v * M``, translation in
  the 4th row.
* D3DLIGHT9 fields in C order: Type, Diffuse, Specular, Ambient (D3DCOLORVALUE r, g, b, a),
  Position, Direction (x, y, z), Range, Falloff, Attenuation0, Attenuation1, Attenuation2,
  Theta, Phi. Fields omitted from a C aggregate initialiser are zero (C zero-initialisation of
  a static const); those are written here as 0.0 and marked "omitted -> 0".
* Enum names are kept as strings. For reference (values from d3d9types.h, NOT from visual.c):
  D3DLIGHT_POINT = 1, D3DLIGHT_SPOT = 2, D3DLIGHT_DIRECTIONAL = 3;
  D3DMCS_MATERIAL = 0, D3DMCS_COLOR1 = 1, D3DMCS_COLOR2 = 2.
* Render target: every device comes from ``create_device``: 640x480 back buffer,
  D3DFMT_A8R8G8B8, D24S8 depth, windowed, D3DCREATE_HARDWARE_VERTEXPROCESSING. None of the three
  functions calls SetViewport, so the viewport is the default full 640x480 (MinZ 0, MaxZ 1).
* Lines starting "NOTE (not from visual.c)" are interpretation or documented D3D9 defaults,
  not source text.

todo_wine / broken
------------------
In the version read, none of the checks in the three functions is wrapped in ``todo_wine``,
``todo_wine_if`` or ``broken()``.
"""

# ---------------------------------------------------------------------------------------------
# Shared helpers
# ---------------------------------------------------------------------------------------------

BACKBUFFER = {"width": 640, "height": 480, "format": "D3DFMT_A8R8G8B8", "depth": "D3DFMT_D24S8"}

# getPixelColor(device, x, y) returns (pixel & 0x00ffffff).
READBACK_MASK = 0x00FFFFFF

IDENTITY = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
]

# ---------------------------------------------------------------------------------------------
# lighting_test
# ---------------------------------------------------------------------------------------------

LIGHTING_TEST = {
    "function": "lighting_test",
    "fvf_no_normal": "D3DFVF_XYZ | D3DFVF_DIFFUSE",                    # `fvf`
    "fvf_normal": "D3DFVF_XYZ | D3DFVF_DIFFUSE | D3DFVF_NORMAL",       # `nfvf`
    "matrices": {
        "mat": IDENTITY,
        "mat_singular": [
            [1.0, 0.0, 1.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [1.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.5, 1.0],
        ],
        "mat_transf": [
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0, 0.0],
            [10.0, 10.0, 10.0, 1.0],
        ],
        "mat_nonaffine": [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, -1.0],
            [10.0, 10.0, 10.0, 0.0],
        ],
    },
    # Vertex arrays: (position xyz, diffuse D3DCOLOR) ...
    "vertices_no_normal": {
        "unlitquad": [
            ((-1.0, -1.0, 0.1), 0xFFFF0000),
            ((-1.0, 0.0, 0.1), 0xFFFF0000),
            ((0.0, 0.0, 0.1), 0xFFFF0000),
            ((0.0, -1.0, 0.1), 0xFFFF0000),
        ],
        "litquad": [
            ((-1.0, 0.0, 0.1), 0xFF00FF00),
            ((-1.0, 1.0, 0.1), 0xFF00FF00),
            ((0.0, 1.0, 0.1), 0xFF00FF00),
            ((0.0, 0.0, 0.1), 0xFF00FF00),
        ],
        # drawn as D3DPT_TRIANGLESTRIP (2 primitives), not with `indices`
        "lighting_test": [
            ((-1.0, -1.0, 0.1), 0x8000FF00),
            ((1.0, -1.0, 0.1), 0x80000000),
            ((-1.0, 1.0, 0.1), 0x8000FF00),
            ((1.0, 1.0, 0.1), 0x80000000),
        ],
    },
    # ... and (position xyz, normal xyz, diffuse D3DCOLOR)
    "vertices_normal": {
        "unlitnquad": [
            ((0.0, -1.0, 0.1), (1.0, 1.0, 1.0), 0xFF0000FF),
            ((0.0, 0.0, 0.1), (1.0, 1.0, 1.0), 0xFF0000FF),
            ((1.0, 0.0, 0.1), (1.0, 1.0, 1.0), 0xFF0000FF),
            ((1.0, -1.0, 0.1), (1.0, 1.0, 1.0), 0xFF0000FF),
        ],
        "litnquad": [
            ((0.0, 0.0, 0.1), (1.0, 1.0, 1.0), 0xFFFFFF00),
            ((0.0, 1.0, 0.1), (1.0, 1.0, 1.0), 0xFFFFFF00),
            ((1.0, 1.0, 0.1), (1.0, 1.0, 1.0), 0xFFFFFF00),
            ((1.0, 0.0, 0.1), (1.0, 1.0, 1.0), 0xFFFFFF00),
        ],
        "nquad": [
            ((-1.0, -1.0, 0.0), (0.0, 0.0, -1.0), 0xFF0000FF),
            ((-1.0, 1.0, 0.0), (0.0, 0.0, -1.0), 0xFF0000FF),
            ((1.0, 1.0, 0.0), (0.0, 0.0, -1.0), 0xFF0000FF),
            ((1.0, -1.0, 0.0), (0.0, 0.0, -1.0), 0xFF0000FF),
        ],
        "rotatedquad": [
            ((-10.0, -11.0, 11.0), (-1.0, 0.0, 0.0), 0xFF0000FF),
            ((-10.0, -9.0, 11.0), (-1.0, 0.0, 0.0), 0xFF0000FF),
            ((-10.0, -9.0, 9.0), (-1.0, 0.0, 0.0), 0xFF0000FF),
            ((-10.0, -11.0, 9.0), (-1.0, 0.0, 0.0), 0xFF0000FF),
        ],
        "translatedquad": [
            ((-11.0, -11.0, -10.0), (0.0, 0.0, -1.0), 0xFF0000FF),
            ((-11.0, -9.0, -10.0), (0.0, 0.0, -1.0), 0xFF0000FF),
            ((-9.0, -9.0, -10.0), (0.0, 0.0, -1.0), 0xFF0000FF),
            ((-9.0, -11.0, -10.0), (0.0, 0.0, -1.0), 0xFF0000FF),
        ],
    },
    # DrawIndexedPrimitiveUP(D3DPT_TRIANGLELIST, 0, 4, 2, indices, D3DFMT_INDEX16, ...)
    "indices": [0, 1, 2, 2, 3, 0],
    # Device state set once at the start (before part 1):
    "initial_state": {
        "clear_color": 0xFFFFFFFF,
        "D3DTS_WORLDMATRIX(0)": "mat",
        "D3DTS_VIEW": "mat",
        "D3DTS_PROJECTION": "mat",
        "D3DRS_CLIPPING": False,
        "D3DRS_ZENABLE": False,
        "D3DRS_FOGENABLE": False,
        "D3DRS_STENCILENABLE": False,
        "D3DRS_CULLMODE": "D3DCULL_NONE",
    },
    # Part 1: four quads drawn in ONE scene (no SetLight, no LightEnable, no SetMaterial yet),
    # then four pixels read. Each quad covers one screen quadrant.
    "part1_draws": [
        # (vertex array, FVF, D3DRS_LIGHTING)
        ("unlitquad", "D3DFVF_XYZ | D3DFVF_DIFFUSE", False),
        ("litquad", "D3DFVF_XYZ | D3DFVF_DIFFUSE", True),
        ("unlitnquad", "D3DFVF_XYZ | D3DFVF_DIFFUSE | D3DFVF_NORMAL", False),
        ("litnquad", "D3DFVF_XYZ | D3DFVF_DIFFUSE | D3DFVF_NORMAL", True),
    ],
    "part1_expected": [
        # (x, y, expected, tolerance, source comment)  -- compared with ==
        (160, 360, 0x00FF0000, 0, "Lower left quad - unlit without normals"),
        (160, 120, 0x00000000, 0, "Upper left quad - lit without normals"),
        (480, 360, 0x000000FF, 0, "Lower left quad - unlit with normals"),  # sic: lower right
        (480, 120, 0x00000000, 0, "Upper left quad - lit with normals"),  # sic: upper right
    ],
    # Part 2: IDirect3DDevice9_LightEnable(device, 0, TRUE) -- SetLight is never called for
    # light 0 in this function. FVF is still nfvf, D3DRS_LIGHTING still TRUE (last set before the
    # litnquad draw). For each case: SetTransform(D3DTS_WORLD, world), Clear(0xffffffff), draw
    # the quad with `indices`, read pixel (320, 240), compare with ==.
    # NOTE (not from visual.c): per the IDirect3DDevice9::LightEnable documentation, enabling a
    # light index that was never set creates D3DLIGHT_DIRECTIONAL, Diffuse (1,1,1,0),
    # Specular 0, Ambient 0, Position (0,0,0), Direction (0,0,1), Range/Falloff/Att0-2/Theta/Phi 0.
    # The material is whatever the device default is (SetMaterial not called yet); D3DRS_AMBIENT,
    # D3DRS_COLORVERTEX and D3DRS_DIFFUSEMATERIALSOURCE are not set (device defaults).
    "part2_cases": [
        {"world": "mat", "quad": "nquad", "x": 320, "y": 240, "expected": 0x000000FF,
         "tolerance": 0, "message": "Lit quad with light"},
        {"world": "mat_singular", "quad": "nquad", "x": 320, "y": 240, "expected": 0x000000FF,
         "tolerance": 0, "message": "Lit quad with singular world matrix"},
        {"world": "mat_transf", "quad": "rotatedquad", "x": 320, "y": 240, "expected": 0x000000FF,
         "tolerance": 0, "message": "Lit quad with transformation matrix"},
        {"world": "mat_nonaffine", "quad": "translatedquad", "x": 320, "y": 240,
         "expected": 0x00000000, "tolerance": 0, "message": "Lit quad with non-affine matrix"},
    ],
    # Part 3: SetTransform(D3DTS_WORLD, mat); LightEnable(0, FALSE) (so no light is enabled);
    # D3DRS_LIGHTING still TRUE. No Clear before this draw (the target still holds the last
    # part-2 frame). Drawn with FVF D3DFVF_XYZ | D3DFVF_DIFFUSE as a TRIANGLESTRIP of
    # `lighting_test` vertices (alpha 0x80 in the vertex colours).
    "part3_state": {
        "material": {
            "Diffuse": (0.0, 0.0, 0.0, 1.0),
            "Ambient": (0.0, 0.0, 0.0, 0.0),
            "Specular": (0.0, 0.0, 0.0, 0.0),
            "Emissive": (0.0, 0.0, 0.0, 0.0),
            "Power": 0.0,
        },
        "D3DRS_DIFFUSEMATERIALSOURCE": "D3DMCS_MATERIAL",
        "D3DRS_SPECULARMATERIALSOURCE": "D3DMCS_MATERIAL",
        "D3DTSS_COLOROP[0]": "D3DTOP_SELECTARG1",
        "D3DTSS_COLORARG1[0]": "D3DTA_DIFFUSE | D3DTA_ALPHAREPLICATE",
        "draw": ("lighting_test", "D3DFVF_XYZ | D3DFVF_DIFFUSE", "D3DPT_TRIANGLESTRIP", 2),
    },
    "part3_expected": [
        # the output colour is the lit diffuse ALPHA replicated into RGB
        (320, 240, 0x00FFFFFF, 0, "Lit vertex alpha test"),
    ],
}

# ---------------------------------------------------------------------------------------------
# test_specular_lighting
# ---------------------------------------------------------------------------------------------

# Vertex grid: vertices_side = 5; for y in 0..4, for x in 0..4 (row-major, index = y*5 + x):
#   position = (x * 2.0f / (vertices_side - 1) - 1.0f, y * 2.0f / (vertices_side - 1) - 1.0f, 1.0f)
#   normal   = (0.0f, 0.0f, -1.0f)
# i.e. x, y in {-1.0, -0.5, 0.0, 0.5, 1.0}, z = 1.0 for all 25 vertices.
# Index buffer (indices_count = 4*4*2*3 = 96, D3DFMT_INDEX16, D3DPT_TRIANGLELIST, 32 triangles):
#   for y in 0..3, for x in 0..3:
#     y*5+x+1, y*5+x, (y+1)*5+x,   y*5+x+1, (y+1)*5+x, (y+1)*5+x+1
SPECULAR_GRID = {
    "vertices_side": 5,
    "positions_x": [-1.0, -0.5, 0.0, 0.5, 1.0],  # x*2/(5-1) - 1 for x = 0..4
    "positions_y": [-1.0, -0.5, 0.0, 0.5, 1.0],  # y*2/(5-1) - 1 for y = 0..4
    "position_z": 1.0,
    "normal": (0.0, 0.0, -1.0),
    "vertex_order": "index = y * 5 + x",
    "index_pattern_per_cell": ["y*5+x+1", "y*5+x", "(y+1)*5+x",
                               "y*5+x+1", "(y+1)*5+x", "(y+1)*5+x+1"],
    "indices_count": 96,
    "primitive": "D3DPT_TRIANGLELIST",
    "fvf": "D3DFVF_XYZ | D3DFVF_NORMAL",
}

SPECULAR_STATE = {
    "D3DTS_WORLD": IDENTITY,
    "D3DTS_VIEW": IDENTITY,
    "D3DTS_PROJECTION": IDENTITY,
    "D3DRS_CLIPPING": False,
    "D3DRS_ZENABLE": False,
    "D3DRS_FOGENABLE": False,
    "LightEnable(0)": True,
    "D3DRS_SPECULARENABLE": True,
    # per case: SetLight(0, light), D3DRS_LOCALVIEWER = local_viewer, SetMaterial(below)
    "clear_color": 0xFF00FF00,  # cleared before every case (green; never expected anywhere)
    # NOTE (not from visual.c): D3DRS_LIGHTING, D3DRS_NORMALIZENORMALS, D3DRS_AMBIENT,
    # D3DRS_COLORVERTEX and the *MATERIALSOURCE states are not set by this function, so they are
    # the device defaults (documented D3D9 defaults: LIGHTING TRUE, NORMALIZENORMALS FALSE,
    # AMBIENT 0, COLORVERTEX TRUE, DIFFUSE=COLOR1 / SPECULAR=COLOR2 / AMBIENT,EMISSIVE=MATERIAL);
    # the FVF has no colour, so every material colour comes from the material below.
}

# memset(&material, 0, ...); Specular = (1,1,1,1); Power = tests[i].specular_power
SPECULAR_MATERIAL = {
    "Diffuse": (0.0, 0.0, 0.0, 0.0),
    "Ambient": (0.0, 0.0, 0.0, 0.0),
    "Specular": (1.0, 1.0, 1.0, 1.0),
    "Emissive": (0.0, 0.0, 0.0, 0.0),
    "Power": "per case (specular_power)",
}

SPECULAR_LIGHTS = {
    "directional": {
        "Type": "D3DLIGHT_DIRECTIONAL",
        "Diffuse": (0.0, 0.0, 0.0, 0.0),
        "Specular": (1.0, 1.0, 1.0, 0.0),
        "Ambient": (0.0, 0.0, 0.0, 0.0),
        "Position": (0.0, 0.0, 0.0),
        "Direction": (0.0, 0.0, 1.0),
        "Range": 0.0,         # omitted -> 0
        "Falloff": 0.0,       # omitted -> 0
        "Attenuation0": 0.0,  # omitted -> 0
        "Attenuation1": 0.0,  # omitted -> 0
        "Attenuation2": 0.0,  # omitted -> 0
        "Theta": 0.0,         # omitted -> 0
        "Phi": 0.0,           # omitted -> 0
    },
    "point": {
        "Type": "D3DLIGHT_POINT",
        "Diffuse": (0.0, 0.0, 0.0, 0.0),
        "Specular": (1.0, 1.0, 1.0, 0.0),
        "Ambient": (0.0, 0.0, 0.0, 0.0),
        "Position": (0.0, 0.0, 0.0),
        "Direction": (0.0, 0.0, 0.0),
        "Range": 100.0,
        "Falloff": 0.0,
        "Attenuation0": 0.0,
        "Attenuation1": 0.0,
        "Attenuation2": 1.0,
        "Theta": 0.0,         # omitted -> 0
        "Phi": 0.0,           # omitted -> 0
    },
    "spot": {
        "Type": "D3DLIGHT_SPOT",
        "Diffuse": (0.0, 0.0, 0.0, 0.0),
        "Specular": (1.0, 1.0, 1.0, 0.0),
        "Ambient": (0.0, 0.0, 0.0, 0.0),
        "Position": (0.0, 0.0, 0.0),
        "Direction": (0.0, 0.0, 1.0),
        "Range": 100.0,
        "Falloff": 1.0,
        "Attenuation0": 0.0,
        "Attenuation1": 0.0,
        "Attenuation2": 1.0,
        # Source: `M_PI / 12.0f, M_PI / 3.0f` (full cone angles, stored as float in D3DLIGHT9).
        # The numbers are those expressions evaluated in double precision; the device sees
        # them rounded to float32.
        "Theta": 0.2617993877991494,  # M_PI / 12.0f
        "Phi": 1.0471975511965976,    # M_PI / 3.0f
        "Theta_src": "M_PI / 12.0f",
        "Phi_src": "M_PI / 3.0f",
    },
    # Source comment: "The chosen range value makes the test fail when using a manhattan
    # distance metric vs the correct euclidean distance."
    "point_range": {
        "Type": "D3DLIGHT_POINT",
        "Diffuse": (0.0, 0.0, 0.0, 0.0),
        "Specular": (1.0, 1.0, 1.0, 0.0),
        "Ambient": (0.0, 0.0, 0.0, 0.0),
        "Position": (0.0, 0.0, 0.0),
        "Direction": (0.0, 0.0, 0.0),
        "Range": 1.2,
        "Falloff": 0.0,
        "Attenuation0": 0.0,
        "Attenuation1": 0.0,
        "Attenuation2": 1.0,
        "Theta": 0.0,         # omitted -> 0
        "Phi": 0.0,           # omitted -> 0
    },
    "point_side": {
        "Type": "D3DLIGHT_POINT",
        "Diffuse": (0.0, 0.0, 0.0, 0.0),
        "Specular": (1.0, 1.0, 1.0, 0.0),
        "Ambient": (0.0, 0.0, 0.0, 0.0),
        "Position": (-1.1, 0.0, 1.1),
        "Direction": (0.0, 0.0, 0.0),
        "Range": 100.0,
        "Falloff": 0.0,
        "Attenuation0": 0.0,
        "Attenuation1": 0.0,
        "Attenuation2": 1.0,
        "Theta": 0.0,         # omitted -> 0
        "Phi": 0.0,           # omitted -> 0
    },
}

# Expected tables: lists of (x, y, D3DCOLOR), in source order. Checked with
# color_match(getPixelColor(x, y), colour, 1), i.e. per-channel tolerance 1.
# NOTE (not from visual.c): with identity world/view/projection and the default 640x480
# viewport, screen x = (X + 1) * 320 and screen y = (1 - Y) * 240, so the nine checked pixels
# (x in {160, 320, 480}, y in {120, 240, 360}) map to X in {-0.5, 0, 0.5} and
# Y in {0.5, 0, -0.5}: each is exactly one of the 9 interior vertices of the 5x5 grid
# (D3D9 samples pixel centres at integer coordinates), e.g. (160, 120) <-> vertex (-0.5, 0.5, 1),
# (320, 240) <-> vertex (0, 0, 1). The grid is symmetric, so the tables have three distinct
# values: "corner" pixels (|X| = |Y| = 0.5), "edge" pixels (one of X, Y is 0) and the centre.
SPECULAR_EXPECTED = {
    "expected_directional": [
        (160, 120, 0x00FFFFFF), (320, 120, 0x00FFFFFF), (480, 120, 0x00FFFFFF),
        (160, 240, 0x00FFFFFF), (320, 240, 0x00FFFFFF), (480, 240, 0x00FFFFFF),
        (160, 360, 0x00FFFFFF), (320, 360, 0x00FFFFFF), (480, 360, 0x00FFFFFF),
    ],
    "expected_directional_local": [
        (160, 120, 0x003C3C3C), (320, 120, 0x00717171), (480, 120, 0x003C3C3C),
        (160, 240, 0x00717171), (320, 240, 0x00FFFFFF), (480, 240, 0x00717171),
        (160, 360, 0x003C3C3C), (320, 360, 0x00717171), (480, 360, 0x003C3C3C),
    ],
    "expected_point": [
        (160, 120, 0x00282828), (320, 120, 0x005A5A5A), (480, 120, 0x00282828),
        (160, 240, 0x005A5A5A), (320, 240, 0x00FFFFFF), (480, 240, 0x005A5A5A),
        (160, 360, 0x00282828), (320, 360, 0x005A5A5A), (480, 360, 0x00282828),
    ],
    "expected_point_local": [
        (160, 120, 0x00000000), (320, 120, 0x00070707), (480, 120, 0x00000000),
        (160, 240, 0x00070707), (320, 240, 0x00FFFFFF), (480, 240, 0x00070707),
        (160, 360, 0x00000000), (320, 360, 0x00070707), (480, 360, 0x00000000),
    ],
    "expected_spot": [
        (160, 120, 0x00000000), (320, 120, 0x00141414), (480, 120, 0x00000000),
        (160, 240, 0x00141414), (320, 240, 0x00FFFFFF), (480, 240, 0x00141414),
        (160, 360, 0x00000000), (320, 360, 0x00141414), (480, 360, 0x00000000),
    ],
    "expected_spot_local": [
        (160, 120, 0x00000000), (320, 120, 0x00020202), (480, 120, 0x00000000),
        (160, 240, 0x00020202), (320, 240, 0x00FFFFFF), (480, 240, 0x00020202),
        (160, 360, 0x00000000), (320, 360, 0x00020202), (480, 360, 0x00000000),
    ],
    "expected_point_range": [
        (160, 120, 0x00000000), (320, 120, 0x005A5A5A), (480, 120, 0x00000000),
        (160, 240, 0x005A5A5A), (320, 240, 0x00FFFFFF), (480, 240, 0x005A5A5A),
        (160, 360, 0x00000000), (320, 360, 0x005A5A5A), (480, 360, 0x00000000),
    ],
    "expected_point_side": [
        (160, 120, 0x00000000), (320, 120, 0x00000000), (480, 120, 0x00000000),
        (160, 240, 0x00000000), (320, 240, 0x00000000), (480, 240, 0x00000000),
        (160, 360, 0x00000000), (320, 360, 0x00000000), (480, 360, 0x00000000),
    ],
    "expected_directional_0": [
        (160, 120, 0x00FFFFFF), (320, 120, 0x00FFFFFF), (480, 120, 0x00FFFFFF),
        (160, 240, 0x00FFFFFF), (320, 240, 0x00FFFFFF), (480, 240, 0x00FFFFFF),
        (160, 360, 0x00FFFFFF), (320, 360, 0x00FFFFFF), (480, 360, 0x00FFFFFF),
    ],
    "expected_directional_local_0": [
        (160, 120, 0x00FFFFFF), (320, 120, 0x00FFFFFF), (480, 120, 0x00FFFFFF),
        (160, 240, 0x00FFFFFF), (320, 240, 0x00FFFFFF), (480, 240, 0x00FFFFFF),
        (160, 360, 0x00FFFFFF), (320, 360, 0x00FFFFFF), (480, 360, 0x00FFFFFF),
    ],
    "expected_point_0": [
        (160, 120, 0x00AAAAAA), (320, 120, 0x00CCCCCC), (480, 120, 0x00AAAAAA),
        (160, 240, 0x00CCCCCC), (320, 240, 0x00FFFFFF), (480, 240, 0x00CCCCCC),
        (160, 360, 0x00AAAAAA), (320, 360, 0x00CCCCCC), (480, 360, 0x00AAAAAA),
    ],
    "expected_spot_0": [
        (160, 120, 0x00000000), (320, 120, 0x002E2E2E), (480, 120, 0x00000000),
        (160, 240, 0x002E2E2E), (320, 240, 0x00FFFFFF), (480, 240, 0x002E2E2E),
        (160, 360, 0x00000000), (320, 360, 0x002E2E2E), (480, 360, 0x00000000),
    ],
    "expected_point_range_0": [
        (160, 120, 0x00000000), (320, 120, 0x00CCCCCC), (480, 120, 0x00000000),
        (160, 240, 0x00CCCCCC), (320, 240, 0x00FFFFFF), (480, 240, 0x00CCCCCC),
        (160, 360, 0x00000000), (320, 360, 0x00CCCCCC), (480, 360, 0x00000000),
    ],
}

# tests[] in source order; "case" is the index i printed in the failure message.
# Cases 8-14 are absent from the older version 009765bb (see module docstring).
SPECULAR_TESTS = [
    {"case": 0, "light": "directional", "local_viewer": False, "specular_power": 30.0,
     "expected": "expected_directional"},
    {"case": 1, "light": "directional", "local_viewer": True, "specular_power": 30.0,
     "expected": "expected_directional_local"},
    {"case": 2, "light": "point", "local_viewer": False, "specular_power": 30.0,
     "expected": "expected_point"},
    {"case": 3, "light": "point", "local_viewer": True, "specular_power": 30.0,
     "expected": "expected_point_local"},
    {"case": 4, "light": "spot", "local_viewer": False, "specular_power": 30.0,
     "expected": "expected_spot"},
    {"case": 5, "light": "spot", "local_viewer": True, "specular_power": 30.0,
     "expected": "expected_spot_local"},
    {"case": 6, "light": "point_range", "local_viewer": False, "specular_power": 30.0,
     "expected": "expected_point_range"},
    {"case": 7, "light": "point_side", "local_viewer": True, "specular_power": 0.0,
     "expected": "expected_point_side"},
    {"case": 8, "light": "directional", "local_viewer": False, "specular_power": 0.0,
     "expected": "expected_directional_0"},
    {"case": 9, "light": "directional", "local_viewer": True, "specular_power": 0.0,
     "expected": "expected_directional_local_0"},
    {"case": 10, "light": "point", "local_viewer": False, "specular_power": 0.0,
     "expected": "expected_point_0"},
    {"case": 11, "light": "point", "local_viewer": True, "specular_power": 0.0,
     "expected": "expected_point_0"},  # same table as case 10 (source reuses it)
    {"case": 12, "light": "spot", "local_viewer": False, "specular_power": 0.0,
     "expected": "expected_spot_0"},
    {"case": 13, "light": "spot", "local_viewer": True, "specular_power": 0.0,
     "expected": "expected_spot_0"},  # same table as case 12 (source reuses it)
    {"case": 14, "light": "point_range", "local_viewer": False, "specular_power": 0.0,
     "expected": "expected_point_range_0"},
]

SPECULAR_TOLERANCE = 1  # color_match(color, expected, 1)

TEST_SPECULAR_LIGHTING = {
    "function": "test_specular_lighting",
    "grid": SPECULAR_GRID,
    "state": SPECULAR_STATE,
    "material": SPECULAR_MATERIAL,
    "lights": SPECULAR_LIGHTS,
    "expected": SPECULAR_EXPECTED,
    "tests": SPECULAR_TESTS,
    "tolerance": SPECULAR_TOLERANCE,
}

# ---------------------------------------------------------------------------------------------
# test_color_vertex
# ---------------------------------------------------------------------------------------------

# Vertex declarations: (Stream, Offset, Type, Method, Usage, UsageIndex), then D3DDECL_END().
# All Methods are D3DDECLMETHOD_DEFAULT. Only stream 0 ever has data (DrawPrimitiveUP), so
# elements on streams 1 and 2 read from unbound streams.
COLOR_VERTEX_DECLS = {
    "decl_elements_missing_diffuse": [
        (0, 0, "D3DDECLTYPE_FLOAT3", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_POSITION", 0),
        (0, 12, "D3DDECLTYPE_D3DCOLOR", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_COLOR", 1),
        (1, 0, "D3DDECLTYPE_D3DCOLOR", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_COLOR", 0),
    ],
    "decl_elements_missing_specular": [
        (0, 0, "D3DDECLTYPE_FLOAT3", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_POSITION", 0),
        (0, 12, "D3DDECLTYPE_D3DCOLOR", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_COLOR", 0),
        (2, 0, "D3DDECLTYPE_D3DCOLOR", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_COLOR", 1),
    ],
    "decl_elements_missing_both": [
        (0, 0, "D3DDECLTYPE_FLOAT3", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_POSITION", 0),
        (1, 0, "D3DDECLTYPE_D3DCOLOR", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_COLOR", 0),
        (2, 0, "D3DDECLTYPE_D3DCOLOR", "D3DDECLMETHOD_DEFAULT", "D3DDECLUSAGE_COLOR", 1),
    ],
}

# Quad: struct {vec3 position; DWORD diffuse; DWORD specular;} (20 bytes), drawn with
# DrawPrimitiveUP(D3DPT_TRIANGLESTRIP, 2, quad, sizeof(*quad)) -- the stride is always 20 bytes,
# whatever the FVF says.
COLOR_VERTEX_QUAD = [
    ((-1.0, -1.0, 0.0), 0xFFFF0000, 0xFF00FF00),
    ((-1.0, 1.0, 0.0), 0xFFFF0000, 0xFF00FF00),
    ((1.0, -1.0, 0.0), 0xFFFF0000, 0xFF00FF00),
    ((1.0, 1.0, 0.0), 0xFFFF0000, 0xFF00FF00),
]

COLOR_VERTEX_STATE = {
    "D3DRS_LIGHTING": True,
    "D3DRS_AMBIENT": 0xFFFFFFFF,
    # memset(&material, 0, ...); Ambient.b = 0.5f; Emissive.b = 0.25f
    "material": {
        "Diffuse": (0.0, 0.0, 0.0, 0.0),
        "Ambient": (0.0, 0.0, 0.5, 0.0),
        "Specular": (0.0, 0.0, 0.0, 0.0),
        "Emissive": (0.0, 0.0, 0.25, 0.0),
        "Power": 0.0,
    },
    "clear_color": 0x77777777,  # before every case
    # Not set by this function: transforms (device defaults), lights (none enabled),
    # D3DRS_DIFFUSEMATERIALSOURCE / D3DRS_SPECULARMATERIALSOURCE, D3DRS_SPECULARENABLE.
    # Set per case: D3DRS_COLORVERTEX, D3DRS_AMBIENTMATERIALSOURCE, D3DRS_EMISSIVEMATERIALSOURCE;
    # then either SetVertexDeclaration(decl) or SetFVF(D3DFVF_XYZ | fvf).
    "readback": (320, 240),
    "tolerance": 1,  # color_match(colour, tests[i].result, 1)
}

# Source comment above the table:
#   "The idea here is to set up ambient light parameters in a way that the ambient colour from
#    the material is just passed through. The emissive colour is just passed through anyway. The
#    sum of ambient + emissive should allow deduction of where the material colour came from.
#    Note that in cases without a D3DFVF_DIFFUSE flag the first colour value in the struct will
#    be fed into the specular vertex colour slot."
# "fvf" is OR-ed with D3DFVF_XYZ; it is 0 (and unused) when "decl" is given.
COLOR_VERTEX_TESTS = [
    {"case": 0, "decl": None, "fvf": "D3DFVF_DIFFUSE | D3DFVF_SPECULAR", "color_vertex": False,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x000000C0},

    {"case": 1, "decl": None, "fvf": "D3DFVF_DIFFUSE | D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x00FFFF00},
    {"case": 2, "decl": None, "fvf": "D3DFVF_DIFFUSE | D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_MATERIAL", "emissive": "D3DMCS_COLOR2", "result": 0x0000FF80},
    {"case": 3, "decl": None, "fvf": "D3DFVF_DIFFUSE | D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_MATERIAL", "result": 0x00FF0040},
    {"case": 4, "decl": None, "fvf": "D3DFVF_DIFFUSE | D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR1", "result": 0x00FF0000},
    {"case": 5, "decl": None, "fvf": "D3DFVF_DIFFUSE | D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_COLOR2", "emissive": "D3DMCS_COLOR2", "result": 0x0000FF00},

    {"case": 6, "decl": None, "fvf": "D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x00FF0080},
    {"case": 7, "decl": None, "fvf": "D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_MATERIAL", "result": 0x000000C0},
    {"case": 8, "decl": None, "fvf": "D3DFVF_SPECULAR", "color_vertex": True,
     "ambient": "D3DMCS_MATERIAL", "emissive": "D3DMCS_COLOR2", "result": 0x00FF0080},
    {"case": 9, "decl": None, "fvf": "D3DFVF_DIFFUSE", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x00FF0040},
    {"case": 10, "decl": None, "fvf": "D3DFVF_DIFFUSE", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_MATERIAL", "result": 0x00FF0040},
    {"case": 11, "decl": None, "fvf": "D3DFVF_DIFFUSE", "color_vertex": True,
     "ambient": "D3DMCS_COLOR2", "emissive": "D3DMCS_MATERIAL", "result": 0x000000C0},

    {"case": 12, "decl": None, "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x000000C0},

    {"case": 13, "decl": "decl_elements_missing_diffuse", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x00FF0000},
    {"case": 14, "decl": "decl_elements_missing_diffuse", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_MATERIAL", "result": 0x00000040},
    {"case": 15, "decl": "decl_elements_missing_diffuse", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_MATERIAL", "emissive": "D3DMCS_COLOR2", "result": 0x00FF0080},
    {"case": 16, "decl": "decl_elements_missing_specular", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x00FF0000},
    {"case": 17, "decl": "decl_elements_missing_specular", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_MATERIAL", "result": 0x00FF0040},
    {"case": 18, "decl": "decl_elements_missing_specular", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_MATERIAL", "emissive": "D3DMCS_COLOR2", "result": 0x00000080},
    {"case": 19, "decl": "decl_elements_missing_both", "fvf": "0", "color_vertex": True,
     "ambient": "D3DMCS_COLOR1", "emissive": "D3DMCS_COLOR2", "result": 0x00000000},
]

TEST_COLOR_VERTEX = {
    "function": "test_color_vertex",
    "decls": COLOR_VERTEX_DECLS,
    "quad": COLOR_VERTEX_QUAD,
    "state": COLOR_VERTEX_STATE,
    "tests": COLOR_VERTEX_TESTS,
}

SOURCE = {
    "repository": "wine-mirror/wine",
    "path": "dlls/d3d9/tests/visual.c",
    "commit": "2d5d34951bf40bbdc6076c1d6e329adc9f36c058",
    "older_commit_compared": "009765bb630916a74295f165827833d4aa11a316",
    "functions": ["lighting_test", "test_specular_lighting", "test_color_vertex"],
}
