"""Hypothesis profiles: the suite's examples are fixed by default, so a run is repeatable.

``ci`` (the default): examples derived from each test's name (``derandomize``), no example
database, so every run of the suite, CI's included, tries the same cases. ``explore``: fresh
random examples on each run, kept in ``.hypothesis/`` when they fail, to look for new failing
cases (``python -m pytest --hypothesis-profile=explore``); a case found this way goes into the
test as an ``@example``.
"""

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile("ci")
