"""The package's numba caches follow every compiled module, not only each function's own file."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numba

import mk3s_gym
from mk3s_gym import numba_cache

# A script run in a fresh interpreter: a two-module package whose cached kernel ``a.f`` inlines
# ``b.g``; with ``stamped`` it installs this module's locators for that package, as mk3s_gym does
# for itself.  It prints f().
SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import numba
    root, stamped = Path(sys.argv[1]), sys.argv[2] == "1"
    if stamped:
        from mk3s_gym import numba_cache as nc
        locs = nc.package_locators(root / "pkg", nc.sources_digest(root / "pkg"), module="__main__")
        for c in locs:
            globals()[c.__name__] = c
        numba.config.CACHE_LOCATOR_CLASSES = nc.locator_setting(locs)
    sys.path.insert(0, str(root))
    from pkg.a import f
    print(f())
    """
)


def _package(root: Path, value: int) -> None:
    pkg = root / "pkg"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "b.py").write_text(f"import numba\n\n@numba.njit(cache=True)\ndef g():\n    return {value}\n")
    (pkg / "a.py").write_text(
        "import numba\nfrom .b import g\n\n@numba.njit(cache=True)\ndef f():\n    return g() * 10\n"
    )


def _run(root: Path, stamped: bool) -> int:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(root / "cache")}
    env.pop("NUMBA_CACHE_LOCATOR_CLASSES", None)
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(root), "1" if stamped else "0"], env=env,
                         capture_output=True, text=True, check=True, timeout=300)  # fmt: skip
    return int(out.stdout.strip().splitlines()[-1])


def test_a_change_to_a_called_module_alone_recompiles_its_callers(tmp_path):
    # numba's own stamps: after b.py alone changes, f's cache still loads, with the old g inside.
    plain = tmp_path / "plain"
    plain.mkdir()
    _package(plain, 1)
    assert _run(plain, stamped=False) == 10
    _package(plain, 2)
    assert _run(plain, stamped=False) == 10  # stale: the bug the stamps are for
    # The package's stamps: the same change recompiles f.
    stamped = tmp_path / "stamped"
    stamped.mkdir()
    _package(stamped, 1)
    assert _run(stamped, stamped=True) == 10
    assert _run(stamped, stamped=True) == 10  # unchanged sources: still cached, still right
    _package(stamped, 2)
    assert _run(stamped, stamped=True) == 20


def test_the_digest_covers_the_compiled_modules_only(tmp_path):
    (tmp_path / "k.py").write_text("import numba\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "p.py").write_text("x = 1\n")
    d0 = numba_cache.sources_digest(tmp_path)
    (tmp_path / "sub" / "p.py").write_text("x = 2\n")  # no numba in it: the kernels do not depend on it
    assert numba_cache.sources_digest(tmp_path) == d0
    (tmp_path / "k.py").write_text("import numba  # changed\n")
    d1 = numba_cache.sources_digest(tmp_path)
    assert d1 != d0
    (tmp_path / "sub" / "q.py").write_text("import numba\n")  # a new compiled module
    assert numba_cache.sources_digest(tmp_path) not in (d0, d1)


def test_the_package_uses_its_locators_and_others_keep_numbas(tmp_path):
    assert numba_cache.INSTALLED
    assert numba.config.CACHE_LOCATOR_CLASSES == numba_cache.locator_setting(numba_cache.LOCATORS)
    in_tree = next(c for c in numba_cache.LOCATORS if c.__name__ == "StampedInTreeCacheLocator")
    from mk3s_gym.kinematics import fk_velocity_into

    path = str(Path(mk3s_gym.__file__).parent / "kinematics.py")
    loc = in_tree.from_function(fk_velocity_into.py_func, path)
    assert loc is not None and loc.get_source_stamp()[1] == numba_cache.DIGEST == numba_cache.sources_digest()
    outside = tmp_path / "m.py"
    outside.write_text("def h():\n    return 1\n")
    ns: dict[str, object] = {}
    exec(compile(outside.read_text(), str(outside), "exec"), ns)
    assert in_tree.from_function(ns["h"], str(outside)) is None  # numba's own locator takes it
