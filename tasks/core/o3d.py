"""The one place that imports open3d.

open3d's wheel links ``libusb-1.0.so.0``, which a fresh machine may lack; the PyPI package
``libusb-package`` ships it.  Loading it with ``RTLD_GLOBAL`` before ``import open3d`` makes a
pip-only install work (see ``/work/shared/STACK.md``).  Call :func:`import_open3d` inside the
functions that need open3d, never at module top level, so that importing a task module stays
cheap and does not depend on open3d.
"""

from __future__ import annotations


def import_open3d():
    """Load libusb globally, import open3d and return the module."""
    import ctypes

    import libusb_package

    ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
    import open3d

    return open3d
