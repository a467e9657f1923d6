"""The ``elasticflow`` command line: ``elasticflow <command> [args]``."""

from __future__ import annotations

import importlib
import sys

# command -> (module with a main(argv) -> int, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": (
        "elasticflow.training.train",
        "train a policy (or a baseline) on HDF5 demonstrations",
    ),
    "data": (
        "elasticflow.benchmark.demos",
        "record scripted-expert demonstrations (data metaworld | libero ...)",
    ),
    "eval": ("elasticflow.benchmark.evaluate", "closed-loop evaluation of a policy on a benchmark"),
    "export": (
        "elasticflow.deploy.export",
        "export a trained policy for deployment (aoti, the default for MLP policies;"
        " TorchScript; pt2)",
    ),
    "run": ("elasticflow.benchmark.run", "run an exported policy on a MuJoCo task in real time"),
    "convert": (
        "elasticflow.modeling.convert",
        "convert a legacy .pt checkpoint to safetensors + JSON",
    ),
    "loop-demo": (
        "elasticflow.deploy.loop_demo",
        "real-time loop of the Rust hot path, synthetic policy",
    ),
    "recover-log": (
        "elasticflow.deploy.logger",
        "add the summary to an MCAP log whose run was killed",
    ),
}


def _usage() -> str:
    lines = ["usage: elasticflow <command> [args]", "", "commands:"]
    lines += [f"  {name:12s} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`elasticflow <command> --help` describes a command."]
    return "\n".join(lines)


#: Exit code of a command stopped by Ctrl-C (128 + SIGINT), as shells report it.
INTERRUPTED = 130


def main(argv: list[str] | None = None) -> int:
    """Dispatches ``elasticflow <command> ...`` to the command's module.

    Ctrl-C ends any command with one line and exit code 130 (:data:`INTERRUPTED`), never a
    traceback: every output is written to a temporary and renamed into place, so an interrupt
    leaves each output as it was before or complete. A command with more to say (``train``
    names its last checkpoint) catches the interrupt itself and returns 130."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"elasticflow: unknown command {name!r}; choose from {', '.join(COMMANDS)}",
              file=sys.stderr)  # fmt: skip
        print(_usage(), file=sys.stderr)
        return 2
    try:
        module = importlib.import_module(COMMANDS[name][0])
        return int(module.main(rest))
    except KeyboardInterrupt:
        print(f"elasticflow {name}: interrupted (Ctrl-C); outputs not completed were not written",
              file=sys.stderr)  # fmt: skip
        return INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
