"""Hand diagnostics behind docs/libero.md's "Why the small objects fail" and the camera policy's
closed-loop notes (printed, not JSON). Each follows a policy by hand, a plan every step for the
state policy and every 4 steps for the camera policy, without the evaluation's cross-fade::

    .venv/bin/python experiments/libero_diagnose.py grasp runs/libero/object-ef-s0/last 5 6
    .venv/bin/python experiments/libero_diagnose.py phase runs/libero/object-vision-ef-s0/last
    .venv/bin/python experiments/libero_diagnose.py fit runs/libero/object-vision-ef-s0/last

``grasp CKPT TASK EPISODES``: per episode of ``libero_object/TASK`` (official initial states
0, 1, ...), when the gripper first closes (step, hand-to-object distance, height above the
object's origin, x-y offset, m), the highest lift of the named object and the closest approach.
``fit CKPT``: the camera policy fed the file's own states and frames (teacher-forced).
``phase CKPT``: from the first demonstration's own placement (``reset_random(0)`` of task 0),
the hand and the first planned action beside the demonstration's, every 4 steps.
``drift CKPT DATA``: a state policy's first 7 steps from its first demonstration's placement, its
gripper command and the fingers beside the file's (the hold that closes the fingers).
``rounded CKPT TASKS EPISODES``: a state policy's success with its gripper command rounded to
the expert's values (-1, 0, +1)::

    .venv/bin/python experiments/libero_diagnose.py drift \\
        runs/libero/object-ef-s1-shaped/last data/libero/libero_object_shaped
    .venv/bin/python experiments/libero_diagnose.py rounded \\
        runs/libero/object-ef-s1-shaped/last 0,5,8 5
"""

from __future__ import annotations

import glob
import sys

import numpy as np

from elasticflow._core import resample_chunk
from elasticflow.benchmark.libero import LIBERO, LiberoTask, slot_names
from elasticflow.benchmark.suite import policy_state
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.training.cameras import libero_camera
from elasticflow.training.demo_file import DemoDataset


def grasp(ckpt: str, task_index: int, episodes: int) -> None:
    p = ChunkPolicy(ckpt, nfe=1, seed=0)
    keys = list(p.config.train.state_keys or [])
    task = LIBERO.resolve_tasks(f"libero_object/{task_index}")[0]
    env = LiberoTask(task)
    name = task.split("pick_up_the_")[1].split("_and")[0]
    slot = next(i for i, s in enumerate(slot_names("libero_object")) if s.startswith(name))
    for ep in range(episodes):
        r = env.reset(ep)
        z0 = r.obs["object_slots"].reshape(-1, 11)[slot, 2]
        lift, closest, closed = 0.0, 9.0, None
        for t in range(env.max_steps):
            c = p(policy_state(r.obs, keys)[None], [env.info.instruction])
            a = resample_chunk(c.knots[0], float(c.horizon_s[0]), 20.0)[0]
            r = env.step(a)
            o = r.obs["object_slots"].reshape(-1, 11)[slot]
            d = float(np.linalg.norm(r.obs["ee_pos"] - o[:3]))
            if closed is None and a[6] > 0:
                closed = (t, round(d, 3), round(float(r.obs["ee_pos"][2] - o[2]), 3),
                          np.round(r.obs["ee_pos"][:2] - o[:2], 3).tolist())  # fmt: skip
            lift, closest = max(lift, float(o[2] - z0)), min(closest, d)
            if r.success:
                break
        print(f"ep {ep}: success={r.success} steps={t + 1} first close (t, dist, dz, dxy)="
              f"{closed} max lift={lift:.3f} min dist={closest:.3f}")  # fmt: skip


def drift(ckpt: str, data: str, steps: int = 7) -> None:
    """From the first demonstration's own placement (``reset_random`` of its seed, task 0), per
    step: the policy's y and gripper command on the live state and on the file's state, the
    demonstration's, and both finger openings (m)."""
    import h5py  # type: ignore[import-untyped]

    p = ChunkPolicy(ckpt, nfe=1, seed=0)
    keys = list(p.config.train.state_keys or [])
    env = LiberoTask(LIBERO.resolve_tasks("libero_object/0")[0])
    name = env.task.partition("/")[2]
    with h5py.File(f"{data}/{name}_demo.hdf5") as f:
        g = f["data/demo_0"]
        r = env.reset_random(int(g.attrs["seed"]))
        for t in range(steps):
            live = policy_state(r.obs, keys)
            rec = np.concatenate([g["obs"][k][t].reshape(-1) for k in keys])
            out = []
            for s in (live, rec):
                c = p(s[None], [env.info.instruction])
                out.append(resample_chunk(c.knots[0], float(c.horizon_s[0]), 20.0)[0])

            def show(v: np.ndarray, digits: int) -> list[float]:
                return [round(float(x), digits) for x in v]

            print(f"step {t}: policy (y, grip) live {show(out[0][[1, 6]], 3)} on the file's "
                  f"state {show(out[1][[1, 6]], 3)}, demonstration "
                  f"{show(g['actions'][t][[1, 6]], 3)}; fingers live "
                  f"{show(r.obs['gripper_states'], 4)} file "
                  f"{show(g['obs/gripper_states'][t], 4)}")  # fmt: skip
            r = env.step(out[0])


def rounded(ckpt: str, tasks: str, episodes: int) -> None:
    """Success on ``libero_object`` tasks ``tasks`` (comma-separated), official initial states
    0 .. ``episodes - 1``, a plan every step, with the policy's gripper command rounded to
    -1, 0 or +1 (the expert's own values) before it is executed."""
    p = ChunkPolicy(ckpt, nfe=1, seed=0)
    keys = list(p.config.train.state_keys or [])
    total = 0
    for index in [int(t) for t in tasks.split(",")]:
        env = LiberoTask(LIBERO.resolve_tasks(f"libero_object/{index}")[0])
        won = 0
        for ep in range(episodes):
            r = env.reset(ep)
            for _ in range(env.max_steps):
                c = p(policy_state(r.obs, keys)[None], [env.info.instruction])
                a = resample_chunk(c.knots[0], float(c.horizon_s[0]), 20.0)[0].copy()
                a[6] = float(np.round(a[6]))
                r = env.step(a)
                if r.success:
                    won += 1
                    break
        print(f"task {index}: {won}/{episodes}", flush=True)
        total += won
        env.env.close()
    print(f"total {total}/{episodes * len(tasks.split(','))}")


def fit(ckpt: str) -> None:
    """Teacher-forced: the policy's first 4 actions (mean) from the file's own states and
    frames, beside the demonstration's, at steps 0-120 of demonstrations 0 and 25."""
    p = ChunkPolicy(ckpt, nfe=1, seed=0)
    keys = list(p.config.train.state_keys or [])
    files = sorted(glob.glob("data/libero/libero_object_img64/*.hdf5"))[:2]
    ds = DemoDataset(files, state_keys=keys, image_keys=list(p.image_keys))
    for di in (0, 25):
        d = ds.demos[di]
        for step in (0, 30, 60, 90, 120):
            state = np.concatenate([d.obs[k][step] for k in keys])
            frames = np.stack([d.obs[k][step] for k in p.image_keys])[None]
            c = p(state[None], [d.instruction], images=frames)
            a = resample_chunk(c.knots[0], float(c.horizon_s[0]), 20.0)[:4].mean(0)
            print(f"demo {di} step {step}: policy {np.round(a, 2)} "
                  f"demo {np.round(d.actions[step:step + 4].mean(0), 2)}")  # fmt: skip


def phase(ckpt: str) -> None:
    p = ChunkPolicy(ckpt, nfe=1, seed=0)
    keys = list(p.config.train.state_keys or [])
    files = sorted(glob.glob("data/libero/libero_object_img64/*alphabet*.hdf5"))
    demo = DemoDataset(files, state_keys=keys, image_keys=list(p.image_keys)).demos[0]
    env = LiberoTask(LIBERO.resolve_tasks("libero_object/0")[0], camera=libero_camera(64))
    r = env.reset_random(0)
    for t in range(0, 48, 4):
        c = p(policy_state(r.obs, keys)[None], [env.info.instruction], images=env.frames()[None])
        acts = resample_chunk(c.knots[0], float(c.horizon_s[0]), 20.0)[:4]
        print(
            f"{t}: hand {np.round(r.obs['ee_pos'], 3)} demo {np.round(demo.obs['ee_pos'][t], 3)}"
            f" action {np.round(acts[0][:3], 2)} demo {np.round(demo.actions[t][:3], 2)}"
        )
        for a in acts:
            r = env.step(a)


if __name__ == "__main__":
    args = sys.argv[1:]
    if args[:1] in (["-h"], ["--help"]):
        print(__doc__)
    elif args[:1] == ["grasp"] and len(args) == 4:
        grasp(args[1], int(args[2]), int(args[3]))
    elif args[:1] == ["phase"] and len(args) == 2:
        phase(args[1])
    elif args[:1] == ["fit"] and len(args) == 2:
        fit(args[1])
    elif args[:1] == ["drift"] and len(args) == 3:
        drift(args[1], args[2])
    elif args[:1] == ["rounded"] and len(args) == 4:
        rounded(args[1], args[2], int(args[3]))
    else:
        print(__doc__, file=sys.stderr)
        raise SystemExit(2)
