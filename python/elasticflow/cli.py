"""The ``elasticflow`` command line."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    """Dispatches ``elasticflow <command> ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {
        "loop-demo": "real-time loop of the Rust hot path with a synthetic policy",
    }
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in commands:
        p = argparse.ArgumentParser(prog="elasticflow", description="ElasticFlow command line")
        p.add_argument(
            "command",
            choices=sorted(commands),
            help="; ".join(f"{k}: {v}" for k, v in commands.items()),
        )
        if argv and argv[0] not in ("-h", "--help"):
            p.error(f"unknown command {argv[0]!r}; choose from {', '.join(sorted(commands))}")
        p.print_help()
        return 0 if argv else 2
    if argv[0] == "loop-demo":
        from elasticflow.loop_demo import main as loop_demo

        return loop_demo(argv[1:])
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
