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
    else:
        print(__doc__, file=sys.stderr)
        raise SystemExit(2)
