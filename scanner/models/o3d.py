"""Open3D, loaded on first use, and a way to keep its own warnings off the terminal.

Every module that calls Open3D (clouds, meshes, registration, mesh files and
previews) goes through :func:`open3d` rather than ``import open3d`` at the top:
Open3D takes seconds to import and most commands never need it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import types

    import open3d as o3d

__all__ = ["open3d", "quiet"]


def open3d() -> types.ModuleType:
    """The ``open3d`` module, imported on the first call (later calls are a dict lookup).

    Returns
    -------
    module
        ``open3d`` itself.
    """
    import open3d as module

    return module


def quiet() -> o3d.utility.VerbosityContextManager:
    """A context manager under which Open3D prints errors only, not warnings.

    Open3D warns on its own about failures that triscan reports itself (as one
    line naming the file or the cloud), so its warnings would only repeat
    them in another form.

    Returns
    -------
    open3d.utility.VerbosityContextManager
        Use as ``with quiet(): ...``.
    """
    module = open3d()
    return module.utility.VerbosityContextManager(module.utility.VerbosityLevel.Error)
