"""warpmedyan: mechanochemical dynamics of active cytoskeletal networks on NVIDIA Warp (CPU and CUDA)."""

import importlib.util
import sys
from pathlib import Path


def _attach_source_kernels() -> None:
    """In a source checkout, ``kernels/`` sits beside this package; register it as ``warpmedyan.kernels``.

    An installed wheel carries the same files at ``warpmedyan/kernels/`` (pyproject's package-dir), and
    then there is nothing to do. Either way ``import warpmedyan.kernels.filament`` finds one copy.
    """
    here = Path(__file__).resolve().parent
    source = here.parent / "kernels"
    if (here / "kernels").is_dir() or not (source / "__init__.py").is_file():
        return
    spec = importlib.util.spec_from_file_location(
        f"{__name__}.kernels", source / "__init__.py", submodule_search_locations=[str(source)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)


_attach_source_kernels()

from .scene import Scene, SceneError  # noqa: E402
from .simulation import Simulation  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Scene", "SceneError", "Simulation", "__version__"]
