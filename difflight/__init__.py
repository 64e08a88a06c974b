"""difflight: fit Direct3D 9 style lights to images with a differentiable JAX renderer."""

from ._blending import blend as blend
from ._cache import clear_caches as clear_caches
from ._camera import Camera as Camera
from ._lighting import MODELS as MODELS
from ._lighting import attenuation_factor as attenuation_factor
from ._lighting import shade_vertices as shade_vertices
from ._lighting import spot_factor as spot_factor
from ._lights import DirectionalLight as DirectionalLight
from ._lights import Material as Material
from ._lights import PointLight as PointLight
from ._lights import SpotLight as SpotLight
from ._meshes import Mesh as Mesh
from ._meshes import box as box
from ._meshes import edge_partners as edge_partners
from ._meshes import load_mesh as load_mesh
from ._meshes import merge_meshes as merge_meshes
from ._meshes import quad as quad
from ._raster_plan import Fragments as Fragments
from ._raster_plan import RasterOverflowWarning as RasterOverflowWarning
from ._raster_plan import RasterSettings as RasterSettings
from ._raster_plan import plan_raster as plan_raster
from ._rasterizer import rasterize as rasterize
from ._renderer import rasterize_scene as rasterize_scene
from ._renderer import render as render
from ._renderer import with_sensor as with_sensor
from ._scene import Scene as Scene
from ._scene import plan_scene as plan_scene
from ._scene_file import SceneError as SceneError
from ._scene_file import load_scene as load_scene
from ._shading import VertexMap as VertexMap
from ._shading import interpolate as interpolate
from ._shading import shade_fragments as shade_fragments
from ._shading import vertex_map as vertex_map

from ._cache import enable_persistent_cache as enable_persistent_cache  # noqa: E402
from ._fit import fit as fit  # noqa: E402
from ._fit import fit_batch as fit_batch  # noqa: E402
from ._io import ImageError as ImageError  # noqa: E402
from ._io import read_image as read_image  # noqa: E402
from ._io import write_image as write_image  # noqa: E402
from ._monitor import Monitor as Monitor  # noqa: E402
from ._monitor import PrintMonitor as PrintMonitor  # noqa: E402
from ._monitor import SignalMonitor as SignalMonitor  # noqa: E402
from ._options import DEFAULT_FREE as DEFAULT_FREE  # noqa: E402
from ._options import SOLVERS as SOLVERS  # noqa: E402
from ._options import FitOptions as FitOptions  # noqa: E402
from ._result import FitResult as FitResult  # noqa: E402
from ._result import FitStatus as FitStatus  # noqa: E402
from ._result import Identifiability as Identifiability  # noqa: E402
from ._result import ImageMetrics as ImageMetrics  # noqa: E402
from ._select import Candidate as Candidate  # noqa: E402
from ._select import Selection as Selection  # noqa: E402
from ._select import select_model as select_model  # noqa: E402
from ._version import __version__ as __version__  # noqa: E402
