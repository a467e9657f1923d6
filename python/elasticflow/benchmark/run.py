"""``elasticflow run``: the :class:`~elasticflow.deploy.runner.RealtimeRunner` on a Meta-World task.

The command-line glue between the deployment runtime and the MuJoCo benchmark: it builds a
:class:`~elasticflow.benchmark.metaworld.MetaWorldRobot`, runs the exported policy on it in real
time and prints (and optionally saves) the :class:`~elasticflow.deploy.runner.RunReport`. Exit
codes: 0 done, 1 a fault stopped the run (model failures, sensor faults, a robot error), 2 bad
input (nothing ran), 128 + N a signal (130 for Ctrl-C, also when it arrived as the run was
ending for another reason). On a signal the run stops cleanly: the report is printed, the
``--log`` is closed complete and the ``--json`` report written whole; a Ctrl-C before the run
starts (while the model loads) or after it (while the report is written) ends with one line and
130, and leaves no partial ``--json``.
"""

from __future__ import annotations

import signal
import sys
import warnings
from pathlib import Path
from typing import Any

from elasticflow.checks import check_float, is_blank_text
from elasticflow.deploy.robot import Robot
from elasticflow.deploy.runner import RealtimeRunner, RunReport, format_report
from elasticflow.shipped import SHIPPED

__all__ = ["EXIT_BAD_INPUT", "EXIT_FAULT", "main"]

# ---------------------------------------------------------------------------------------------
# `elasticflow run`
# ---------------------------------------------------------------------------------------------
#: Exit codes of ``elasticflow run`` besides 0: bad input (nothing ran), a fault stopped the run,
#: a signal stopped it (128 + signal number, as shells report).
EXIT_BAD_INPUT = 2
EXIT_FAULT = 1
TRUST_NATIVE_HELP = (
    "run an aoti package's compiled library although it was neither shipped nor compiled on"
    " this machine (it is code: only for a source you trust)"
)


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """The report as strict JSON (NaN and inf as null), written through a link, atomically."""
    from elasticflow.outputs import report_text, write_output

    write_output(path, report_text(data, "run", indent=2), "--json")


def _make_runner(args: Any, robot: Robot) -> RealtimeRunner:
    """The runner of ``elasticflow run``'s arguments."""
    model: Any = args.model
    guidance, horizon = args.guidance_scale, args.horizon
    if str(args.model).startswith("lerobot:"):
        if guidance is not None or horizon is not None:
            raise ValueError("--guidance-scale / --horizon: not settings of a LeRobot policy")
        model = lerobot_model(str(args.model).removeprefix("lerobot:"), args.seed)
    elif args.trust_native:  # the runner builds its model without it: build it here
        from elasticflow.deploy.exported import ExportedPolicy

        model = ExportedPolicy(args.model, guidance_scale=guidance, horizon_s=horizon, threads=1,
                               seed=args.seed, trust_native=True)  # fmt: skip
        guidance = horizon = None
    return RealtimeRunner(
        model,
        robot,
        control_hz=args.control_hz,
        horizon=horizon,
        guidance_scale=guidance,
        log=args.log,
        replan_every=args.replan_every,
        blend_steps=args.blend_steps,
        max_failures=args.max_failures,
        inference_timeout_s=args.inference_timeout_ms / 1e3,
        seed=args.seed,
        overwrite=args.overwrite,
    )


def lerobot_model(path: str, seed: int) -> Any:
    """A policy LeRobot trained (its ``pretrained_model`` folder: ACT, Diffusion Policy, ...)
    as a chunk model of the runner, through the plugin's adapter (``lerobot_policy_elasticflow.
    adapter.LeRobotChunkModel``, Meta-World's state mapped to its features)."""
    import importlib

    try:
        adapter = importlib.import_module("lerobot_policy_elasticflow.adapter")
    except ImportError as e:
        raise ImportError(
            f"--model lerobot:{path} needs lerobot and lerobot_policy_elasticflow: run it in the "
            f"LeRobot environment (bash scripts/lerobot-env.sh; .venv-lerobot/bin/elasticflow run"
            f" ...): {e}"
        ) from e
    return adapter.LeRobotChunkModel(path, features="metaworld", seed=seed)


def _model_meta(model_file: str | Path) -> dict[str, Any]:
    """An export's metadata (``{}`` for a LeRobot policy; a missing or unreadable file is left
    to the runner's own error)."""
    from elasticflow.deploy.exported import ModelFileError, _read_metadata, resolve_exported_path

    if str(model_file).startswith("lerobot:"):
        return {}
    try:
        path = resolve_exported_path(model_file)
        _, meta = _read_metadata(path)
    except (ModelFileError, OSError):
        return {}
    return dict(meta)


def _model_camera(model_file: str | Path) -> Any:
    """The :class:`~elasticflow.config.Camera` a pixel policy's export was trained with (its
    metadata), ``None`` for a state policy."""
    from elasticflow.config import Camera

    cam = _model_meta(model_file).get("camera")
    return Camera.from_dict(cam, f"{model_file}: camera") if cam is not None else None


def is_libero_task(task: str) -> bool:
    """Whether ``--task`` names a LIBERO task (``SUITE/NAME`` or ``SUITE/INDEX``)."""
    return task.startswith("libero_") and "/" in task


def _make_robot(args: Any, task: str, model_file: str | Path) -> Robot:
    """The MuJoCo robot of ``elasticflow run``: Meta-World's or LIBERO's, fed the export's state
    keys, with a camera thread when the model is a pixel policy (its training camera, at
    ``--camera-hz``). Raises ValueError for bad settings."""
    from elasticflow.benchmark.metaworld import CAMERA_HZ, CONTROL_HZ, MetaWorldRobot

    camera = _model_camera(model_file)
    if camera is None and args.camera_hz is not None:
        raise ValueError("--camera-hz: the model is a state policy; it takes no camera frames")
    if is_libero_task(task):
        from elasticflow.benchmark import libero

        if args.control_hz not in (None, libero.CONTROL_HZ):
            raise ValueError(f"--control-hz: LIBERO runs at {libero.CONTROL_HZ:g} Hz")
        if camera is not None:
            from elasticflow.training.cameras import check_camera

            try:
                check_camera(camera)
            except ValueError as e:
                raise ValueError(
                    f"--model: {model_file} is not a LIBERO camera policy ({e})"
                ) from None
        meta = _model_meta(model_file)
        keys = [str(k).removeprefix("obs/") for k in meta.get("state_keys", [])]
        return libero.LiberoRobot(
            task, seed=args.seed, episode_steps=args.episode_steps, camera=camera,
            camera_hz=libero.CAMERA_HZ if args.camera_hz is None else args.camera_hz,
            image_keys=meta.get("image_keys") if camera is not None else None,
            **({"state_keys": keys} if keys else {}),
        )  # fmt: skip
    return MetaWorldRobot(
        task,
        seed=args.seed,
        control_hz=CONTROL_HZ if args.control_hz is None else args.control_hz,
        episode_steps=500 if args.episode_steps is None else args.episode_steps,
        camera=camera,
        camera_hz=CAMERA_HZ if args.camera_hz is None else args.camera_hz,
    )


def _task_and_instruction(args: Any) -> tuple[str, str]:
    """``--task`` checked (Meta-World or LIBERO) and the instruction: ``--instruction`` or the
    task's own."""
    if is_libero_task(args.task):
        from elasticflow.benchmark.libero import LIBERO, task_info

        task = LIBERO.resolve_tasks(args.task)[0]
        default = task_info(task).instruction
    else:
        from elasticflow.benchmark.instructions import canonical
        from elasticflow.benchmark.metaworld import _check_task

        task = _check_task(args.task)
        default = canonical(task)
    return task, default if args.instruction is None else args.instruction


def _parser() -> Any:
    """The arguments of ``elasticflow run``."""
    import argparse

    from elasticflow.checks import MAX_LATENCY_MS, add_option, check_count

    ap = argparse.ArgumentParser(
        prog="elasticflow run",
        description="Run an exported policy on a Meta-World or LIBERO task (MuJoCo) in real time"
        " with the RealtimeRunner, and print its report.",
    )
    ap.add_argument("--model", default="default", help="exported model file, 'default' or a"
                    f" shipped model's name ({', '.join(SHIPPED)}), or lerobot:PATH (a policy"
                    " LeRobot trained, its pretrained_model folder; in the LeRobot"
                    " environment)")  # fmt: skip
    ap.add_argument("--task", required=True, help="Meta-World v3 task, e.g. reach-v3, or a"
                    " LIBERO task: SUITE/INDEX or SUITE/NAME, e.g. libero_object/0")  # fmt: skip
    ap.add_argument("--instruction", default=None, help="instruction (default: the task's own)")
    add_option(ap, "--seconds", None, "wall time (default: one 500-step episode)")
    ap.add_argument("--until-success", action="store_true", help="stop at the first success")
    add_option(ap, "--control-hz", None, "control rate (Hz; 400/n)")
    add_option(ap, "--horizon", None, "fixed horizon T (s)")
    add_option(ap, "--guidance-scale", None, "guidance scale w")
    ap.add_argument("--seed", type=int, default=0, help="initial-state and noise seed")
    add_option(
        ap,
        "--replan-every",
        None,
        "control steps between calls (default: the model's operating point)",
    )
    add_option(
        ap,
        "--blend-steps",
        None,
        "cross-fade steps (default: the model's operating point)",
        check=check_count,
        low=0,
        high=10_000,
    )
    add_option(ap, "--max-failures", 5, "consecutive model failures", check=check_count, low=1,
               high=1_000_000)  # fmt: skip
    add_option(ap, "--inference-timeout-ms", 250.0, "slowest acceptable call (ms)",
               check=check_float, low=0.0, low_open=True, high=MAX_LATENCY_MS)  # fmt: skip
    add_option(ap, "--episode-steps", None, "steps before the episode ends (default: 500 on"
               " Meta-World, the suite's step limit on LIBERO)", check=check_count, low=1,
               high=10_000_000)  # fmt: skip
    ap.add_argument("--log", type=Path, default=None, help="write an MCAP log here")
    ap.add_argument("--json", type=Path, default=None, help="write the report as JSON here")
    ap.add_argument("--overwrite", action="store_true",
                    help="replace an existing --log / --json written by elasticflow")  # fmt: skip
    ap.add_argument("--trust-native", action="store_true", help=TRUST_NATIVE_HELP)
    add_option(
        ap,
        "--camera-hz",
        None,
        "a pixel policy's camera rate (Hz; default 20, rendered in its own thread: on"
        " Meta-World a frame every 4 control steps, on LIBERO one a step if the render keeps up)",
        check=check_float,
        low=0.0,
        low_open=True,
        high=1000.0,
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    """``elasticflow run``: the shipped (or any exported) policy on a MuJoCo task, in real time."""
    args = _parser().parse_args(argv)

    def bad(msg: str) -> int:
        print(f"elasticflow run: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT

    try:
        task, instruction = _task_and_instruction(args)
        if is_blank_text(instruction):
            return bad(f"instruction: empty instruction ({instruction!r} has no visible character)")
        from elasticflow.outputs import check_output, distinct_outputs

        distinct_outputs([("--log", args.log), ("--json", args.json)])
        from elasticflow.shipped import shipped_export

        model_file = shipped_export(args.model) or args.model
        for name, p in (("--log", args.log), ("--json", args.json)):
            if p is not None:
                check_output(name, p, inputs=[model_file], overwrite=args.overwrite)
        robot = _make_robot(args, task, model_file)
    except (ValueError, ImportError, ModuleNotFoundError) as e:
        return bad(str(e))
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", UserWarning)
            runner = _make_runner(args, robot)
        for w in caught:
            print(f"elasticflow run: warning: {w.message}", file=sys.stderr)
        report = runner.run(instruction, seconds=args.seconds, until_success=args.until_success)
    except (ValueError, TypeError, FileNotFoundError, ImportError) as e:
        return bad(str(e))
    finally:
        robot.close()
    print(format_report(report))
    if args.json is not None:
        try:
            _write_json(args.json, report.to_dict())
        except (ValueError, OSError) as e:
            print(f"elasticflow run: error: {e}; the report above was not saved", file=sys.stderr)
            return EXIT_FAULT
        print(f"  report            {args.json}")
    return _exit_code(report)


def _exit_code(report: RunReport) -> int:
    """128 + N when signal N arrived during the run (also after another stop reason), 1 when a
    fault stopped it, else 0."""
    stopped_by = report.signal or (
        report.stop_reason if report.stop_reason in ("SIGINT", "SIGTERM") else None
    )
    if stopped_by is not None:
        return 128 + int(signal.Signals[stopped_by])
    faults = ("model_failures", "sensor_faults", "robot_error", "runner_error", "log_error")
    if report.stop_reason in faults:
        return EXIT_FAULT
    return 0
