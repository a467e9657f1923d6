"""Old name of :mod:`elasticflow.benchmark.metaworld`: an alias of it (the same module object).

Kept so that imports written before the package was split by role keep working
(:mod:`elasticflow._moved`); new code imports the new name.
"""

from elasticflow._moved import alias

alias(__name__, "elasticflow.benchmark.metaworld")
