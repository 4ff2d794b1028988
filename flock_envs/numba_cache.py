"""numba's on-disk cache for the kernels, made stale by a change to any of the package's sources.

numba keys a cached kernel on its own source file only. The kernels here inline helpers
from other files (``sensing`` from ``geometry`` and ``realism``, ``dynamics`` from all of
them) and freeze module constants (``params``) into their machine code, so after an edit
of ``sensing.py`` numba would still load ``dynamics._run_kernel`` with the old sensing linked
in, and results would silently follow old code. :func:`install` (run first thing by
``import flock_envs``) puts two locators in front of numba's own: the same cache folders
(``NUMBA_CACHE_DIR`` when set, else ``__pycache__`` beside the source), but every kernel of
the package is stamped with one hash of all its sources (:func:`package_stamp`; the
Gymnasium / PettingZoo faces in ``envs/`` and the MuJoCo engine in ``engines/`` hold no
kernel and are left out). Any edit thus recompiles every kernel once (a minute of CPU, in
a child process: :mod:`flock_envs.warmup`), and a stale kernel is never loaded.
"""

from __future__ import annotations

import hashlib
import os
import warnings

ROOT = os.path.dirname(os.path.abspath(__file__))
#: Sub-packages without kernels: their edits leave the cache valid.
NO_KERNELS = ("envs", "engines")


def package_stamp(root: str = ROOT) -> str:
    """SHA-256 of every ``.py`` file under ``root`` (names and contents, in sorted order),
    except the sub-packages of :data:`NO_KERNELS` and ``__pycache__``."""
    digest = hashlib.sha256()
    for folder, subfolders, files in os.walk(root):
        skip = NO_KERNELS + ("__pycache__",) if folder == root else ("__pycache__",)
        subfolders[:] = sorted(d for d in subfolders if d not in skip)
        for name in sorted(files):
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                digest.update(os.path.relpath(path, root).replace(os.sep, "/").encode() + b"\0")
                with open(path, "rb") as fh:
                    digest.update(fh.read() + b"\0")
    return digest.hexdigest()


_STAMP = package_stamp()


class _PackageStamped:
    """A kernel of this package: stamped with :func:`package_stamp`, not with its own file."""

    def get_source_stamp(self):
        return _STAMP

    @classmethod
    def from_function(cls, py_func, py_file):
        if not os.path.abspath(py_file).startswith(ROOT + os.sep):
            return None
        return super().from_function(py_func, py_file)


try:
    from numba.core import caching as _caching
    from numba.core.caching import InTreeCacheLocator, UserProvidedCacheLocator

    _CacheImpl = getattr(_caching, "CacheImpl", None) or _caching._CacheImpl  # (renamed in numba 0.6x)

    class FlockEnvsUserCacheLocator(_PackageStamped, UserProvidedCacheLocator):
        """``NUMBA_CACHE_DIR``, package-stamped."""

    class FlockEnvsInTreeCacheLocator(_PackageStamped, InTreeCacheLocator):
        """``__pycache__`` beside the source, package-stamped."""

    _MISSING = None
except (ImportError, AttributeError) as exc:  # numba moved its cache internals
    _MISSING = exc


def install() -> bool:
    """Put the package-stamped locators first in numba's list (once); False, with a warning,
    where numba's cache internals are not as expected (numba's per-file stamps then apply)."""
    if _MISSING is not None:
        warnings.warn(f"flock_envs: numba's cache locators not found ({_MISSING}); a kernel cached before an "
                      f"edit of another source file may be loaded stale", RuntimeWarning, stacklevel=2)
        return False
    classes = _CacheImpl._locator_classes
    for cls in (FlockEnvsInTreeCacheLocator, FlockEnvsUserCacheLocator):
        if cls not in classes:
            classes.insert(0, cls)
    return True
