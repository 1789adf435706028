"""numba's on-disk caches of the package, invalidated by a change to any of its compiled modules.

numba stamps a cached function with its own source file only.  The package's kernels call and
inline functions of other modules (a step's run goes through the planner's, the compensator's, the
servo's, the kinematics' and the metrics' kernels), so after a change to one of those alone (a
``git pull`` that touches ``kinematics.py``, say) the callers' caches would still load, holding
the old machine code.  :func:`install` (run when this module is imported, by ``import mk3s_gym``
before its compiled modules) adds a digest of every module
of the package that uses numba to the stamp of each of the package's cached functions: after any
change to them every kernel compiles afresh on first use (about 2 min on 2 vCPUs), and only then.

It goes through numba's ``CACHE_LOCATOR_CLASSES`` setting: the package's locators first, each
declining functions outside the package, then numba's own, so every other function is cached as
before.  Where the user set ``NUMBA_CACHE_LOCATOR_CLASSES``, or numba has no such setting, numba's
stamps apply unchanged.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numba

caching: Any
try:
    from numba.core import caching
except ImportError:  # pragma: no cover - a numba without the module
    caching = None

#: The package's directory: the modules whose cached functions get the digest.
PACKAGE_DIR = Path(__file__).resolve().parent
#: numba's own locators, in numba's order (those this numba has), after the package's.
NUMBA_LOCATORS = tuple(
    f"numba.core.caching.{name}"
    for name in ("UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator", "IPythonCacheLocator",
                 "ZipCacheLocator")  # fmt: skip
    if caching is not None and hasattr(caching, name)
)


def sources_digest(root: Path = PACKAGE_DIR) -> str:
    """SHA-256 (hex) of the relative path and bytes of every ``.py`` file under ``root`` that
    mentions numba."""
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        data = path.read_bytes()
        if b"numba" in data:
            h.update(path.relative_to(root).as_posix().encode() + b"\0")
            h.update(hashlib.sha256(data).digest())
    return h.hexdigest()


def package_locators(root: Path, digest: str, module: str = __name__) -> list[type]:
    """numba's user-provided, in-tree and user-wide cache locators for the functions defined under
    ``root`` only, their stamps extended by ``digest``; named ``Stamped<numba's name>`` in ``module``
    (where numba's setting finds them by name).  Empty where this numba lacks those locators."""
    names = ("UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator")
    if caching is None or not all(hasattr(caching, n) for n in names):
        return []
    prefix = os.path.realpath(root) + os.sep
    out = []
    for name in names:
        base = getattr(caching, name)

        def get_source_stamp(self: Any, _base: Any = base) -> Any:
            return (_base.get_source_stamp(self), digest)

        def from_function(cls: type, py_func: Any, py_file: str, _base: Any = base) -> Any:
            if not os.path.realpath(py_file).startswith(prefix):
                return None  # not the package's: the next locator, numba's own, takes it
            return _base.from_function.__func__(cls, py_func, py_file)

        attrs = {"get_source_stamp": get_source_stamp, "from_function": classmethod(from_function),
                 "digest": digest, "__module__": module}  # fmt: skip
        out.append(type(f"Stamped{name}", (base,), attrs))
    return out


def locator_setting(locators: list[type]) -> str:
    """The value of numba's ``CACHE_LOCATOR_CLASSES`` for ``locators`` first, then numba's own."""
    return ",".join([f"{c.__module__}.{c.__name__}" for c in locators] + list(NUMBA_LOCATORS))


#: The digest of the package's compiled modules (at import).
DIGEST = sources_digest()
#: The package's locators, as module attributes so that numba finds them by name.
LOCATORS = package_locators(PACKAGE_DIR, DIGEST)
for _cls in LOCATORS:
    globals()[_cls.__name__] = _cls


def install() -> bool:
    """Make numba use :data:`LOCATORS` for the package's cached functions (it reads the setting as
    each is decorated, so before the package's compiled modules are imported).  Returns whether
    they are in use."""
    if not LOCATORS or not hasattr(numba.config, "CACHE_LOCATOR_CLASSES"):
        return False
    mine = locator_setting(LOCATORS)
    if numba.config.CACHE_LOCATOR_CLASSES in ("", mine):
        numba.config.CACHE_LOCATOR_CLASSES = mine
        return True
    return False  # the user's own locators stand


INSTALLED = install()
