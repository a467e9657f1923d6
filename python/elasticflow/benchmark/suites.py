"""The benchmark suites by name: what ``--suite`` chooses (the protocol is
:mod:`elasticflow.benchmark.suite`)."""

from __future__ import annotations

from elasticflow.benchmark.suite import Suite

__all__ = ["SUITES", "get_suite"]

#: The suites :func:`get_suite` knows.
SUITES: tuple[str, ...] = ("metaworld", "libero")


def get_suite(name: str) -> Suite:
    """The suite called ``name`` (one of :data:`SUITES`).

    Raises:
        ValueError: an unknown name.
    """
    if name == "metaworld":
        from elasticflow.benchmark.metaworld import METAWORLD

        return METAWORLD
    if name == "libero":
        from elasticflow.benchmark.libero import LIBERO

        return LIBERO
    raise ValueError(f"suite: unknown suite {name!r}; valid: {', '.join(SUITES)}")
