"""Real robot episodes from MetaWorld's scripted expert policies, rendered offline, as :class:`Episode` objects.

One simulated episode gives two episodes of the data set: a **robot** episode from
``robot_camera`` (frames, proprio states, actions) and an action-free **human** episode of the
same motion from ``human_camera`` (frames only), both with affordance annotations.

Choices (MetaWorld 3.x, MuJoCo; rendering needs ``MUJOCO_GL=osmesa`` without a display):

- **Control rate.** The simulator steps at 80 Hz (``frame_skip`` 5 x 2.5 ms). A frame is
  recorded every ``steps_per_frame`` simulator steps, and the scripted policy is queried once
  per frame and its action held for those steps, so the recorded action of frame n is exactly
  what moved the scene to frame n + 1 and a learned policy can be run the same way. The
  default 4 (20 FPS) is chosen because the scripted experts solve these tasks in 40-90
  simulator steps: at 10 FPS a 17-frame clip (1.7 s) would mostly show the arm at rest.
  Episodes run a fixed ``frames`` count (they go on after success, the expert holding).
- **Actions and state** use the common 7-D end-effector layout. MetaWorld's action is
  ``(dx, dy, dz, grip)`` in [-1, 1] (clipped as the simulator clips it); the Sawyer's
  orientation is fixed, so it is stored as ``(dx, dy, dz, 0, 0, 0, grip)``. The state is
  ``(x, y, z, 0, 0, 0, gripper opening)`` from the observation's hand position and finger
  distance. The zero dimensions have std 0 in the statistics, so normalisation only
  centres them (see awam_dist/data/stats.py).
- **Affordance annotation** per frame: the task-relevant point, the first object's position
  (MetaWorld's observation ``obs[4:7]``: puck, drawer handle, button, door handle) or, for
  reach, the goal; plus the gripper's contact region (the tool centre point) while it is
  within ``contact_distance`` of that point. Points are projected with the camera's pose
  and field of view from MuJoCo (``cam_xpos``, ``cam_xmat``, ``cam_fovy``; checked against
  segmentation renders in the tests) and are **visible** only when a ray from the camera
  meets no rendered geometry closer than ``occlusion_margin`` before them (``mj_ray``; the
  arm occluding the object removes the point; the Gaussian stays around what is seen).
- **Cameras.** Several MetaWorld cameras are mounted upside down (their image up axis
  points below the horizon); such images, and the projected points with them, are rotated
  by 180 degrees so that every camera shows the table below the robot.
- **Placements are data, split by construction.** MetaWorld v3's ``reset(seed=...)`` does not
  move the objects: the placement is the MT1 task set with ``set_task`` (its frozen random vector
  of object and goal positions). Each split (``SPLITS``: ``train`` for training, ``val`` for the
  held-out clips, ``dev`` and ``test`` for closed loops) draws from MT1 benchmarks of its own:
  episode i of a split uses block i // 50, an MT1 benchmark seeded from (seed, task, split, block),
  and takes its 50 placements in a drawn order, without replacement (:func:`placement`). Two
  benchmarks draw their placements at random in a continuous space, so two splits share none;
  ``placement_id`` (a hash of the random vector) names a placement, ``meta.json`` records it with
  the split, the benchmark seed, the variant and the reset seed, so an episode can be replayed
  exactly (the tests do) and a test can prove the splits disjoint from the shards.
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass

import numpy as np

from awam_dist.data.clips import Episode
from awam_dist.data.sampler import HUMAN, ROBOT
from awam_dist.data.targets import FrameAnnotation
from awam_dist.seeding import stable_seed

os.environ.setdefault("MUJOCO_GL", "osmesa")

DATASET = "metaworld"
EMBODIMENT = "sawyer"
SIM_HZ = 80.0  # 1 / (frame_skip 5 x timestep 2.5 ms)


@dataclass(frozen=True)
class TaskSpec:
    policy: str  # class name in metaworld.policies
    instructions: tuple[str, ...]
    target: str = "object"  # "object": obs[4:7]; "goal": the task's goal position


TASKS: dict[str, TaskSpec] = {
    "reach-v3": TaskSpec("SawyerReachV3Policy", ("reach to the goal", "move the gripper to the target"), "goal"),
    "push-v3": TaskSpec("SawyerPushV3Policy", ("push the puck to the goal", "slide the puck to the target")),
    "pick-place-v3": TaskSpec("SawyerPickPlaceV3Policy", ("pick up the puck and place it at the goal",
                                                          "put the puck on the target")),
    "drawer-open-v3": TaskSpec("SawyerDrawerOpenV3Policy", ("open the drawer", "pull the drawer open")),
    "drawer-close-v3": TaskSpec("SawyerDrawerCloseV3Policy", ("close the drawer", "push the drawer shut")),
    "button-press-v3": TaskSpec("SawyerButtonPressV3Policy", ("press the button", "push the button in")),
    "door-open-v3": TaskSpec("SawyerDoorOpenV3Policy", ("open the door", "swing the door open")),
}
DEFAULT_TASKS = ("reach-v3", "push-v3", "drawer-open-v3", "button-press-v3")


@dataclass(frozen=True)
class RecordSettings:
    height: int
    width: int
    frames: int = 25
    steps_per_frame: int = 4
    robot_camera: str = "corner"
    human_camera: str = "corner3"
    contact_distance: float = 0.05  # metres between tool centre and target point for the contact region
    occlusion_margin: float = 0.03  # metres: geometry this much in front of a point or more occludes it

    @property
    def fps(self) -> float:
        return SIM_HZ / self.steps_per_frame


def task_spec(task: str) -> TaskSpec:
    if task not in TASKS:
        raise ValueError(f"unknown MetaWorld task {task!r}; known: {', '.join(sorted(TASKS))}")
    return TASKS[task]


class Camera:
    """A MuJoCo camera's projection, with the 180-degree turn of upside-down cameras."""

    def __init__(self, model, data, name: str, height: int, width: int):
        import mujoco

        self.name, self.height, self.width = name, height, width
        self.id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if self.id < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"no camera {name!r}; this scene has {', '.join(names)}")
        self.model, self.data = model, data
        self.focal = 0.5 * height / np.tan(np.deg2rad(model.cam_fovy[self.id]) / 2)
        self.rotated = bool(self.rotation()[2, 1] < 0)  # image up (camera y) points downward

    def rotation(self) -> np.ndarray:
        return self.data.cam_xmat[self.id].reshape(3, 3)  # columns: camera x (right), y (up), z (backward)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N, 3] -> pixel-centre coordinates [N, 2] (x = column, y = row) and depth [N] (metres)."""
        local = (np.asarray(points, dtype=np.float64) - self.data.cam_xpos[self.id]) @ self.rotation()
        depth = -local[:, 2]
        x = self.width / 2 - 0.5 + self.focal * local[:, 0] / depth
        y = self.height / 2 - 0.5 - self.focal * local[:, 1] / depth
        if self.rotated:
            x, y = self.width - 1 - x, self.height - 1 - y
        return np.stack([x, y], axis=1), depth

    def orient(self, image: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(image[::-1, ::-1]) if self.rotated else image


class Recorder:
    """Renders RGB frames of named cameras for one MetaWorld environment and tests points for occlusion.

    Shadows, reflections and multisampling are off: with OSMesa's software rasteriser they cost
    about 6x the render time (90 ms vs 15 ms a frame here) and matter little at training resolution.
    """

    def __init__(self, env, cameras: list[str], height: int, width: int):
        import mujoco

        env.model.vis.quality.offsamples = 0
        self.renderer = mujoco.Renderer(env.model, height, width)
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.cameras = {name: Camera(env.model, env.data, name, height, width) for name in cameras}
        self.model, self.data = env.model, env.data

    def rgb(self, camera: str) -> np.ndarray:
        self.renderer.update_scene(self.data, camera=camera)
        return self.cameras[camera].orient(self.renderer.render().copy())

    def unoccluded(self, camera: str, points: np.ndarray, margin: float) -> np.ndarray:
        """Per point: no rendered geometry lies between the camera and it, closer than ``margin`` to it."""
        import mujoco

        origin = self.data.cam_xpos[self.cameras[camera].id]
        groups = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)  # the geom groups MuJoCo renders by default
        out = np.zeros(len(points), dtype=bool)
        for i, point in enumerate(points):
            offset = np.asarray(point, dtype=np.float64) - origin
            distance = float(np.linalg.norm(offset))
            hit = mujoco.mj_ray(self.model, self.data, origin, offset / distance, groups, 1, -1,
                                np.zeros(1, dtype=np.int32))
            out[i] = hit < 0 or hit >= distance - margin
        return out

    def close(self) -> None:
        self.renderer.close()


def annotate(camera: Camera, unoccluded: np.ndarray, points: np.ndarray, time: int) -> FrameAnnotation:
    """Project world points into a frame; a point is visible if it is in the frame and not occluded."""
    pixels, depth = camera.project(points)
    inside = (depth > 0) & (np.rint(pixels[:, 0]) >= 0) & (np.rint(pixels[:, 0]) < camera.width) & (
        np.rint(pixels[:, 1]) >= 0) & (np.rint(pixels[:, 1]) < camera.height)
    return FrameAnnotation(time=time, points=pixels, point_visible=inside & unoccluded)


@functools.lru_cache(maxsize=None)
def benchmark(task: str, seed: int):
    """MetaWorld's MT1 benchmark of ``task``: 50 object/goal placements drawn from ``seed`` (takes about 1 s)."""
    import metaworld

    return metaworld.MT1(task, seed=seed % 2 ** 31)


def make_env(task: str, seed: int, variant: int):
    """The task's environment set to placement ``variant`` (modulo 50) of the seed's benchmark."""
    tasks = benchmark(task, seed)
    env = tasks.train_classes[task]()
    env.set_task(tasks.train_tasks[variant % len(tasks.train_tasks)])
    return env


def scripted_policy(task: str):
    import metaworld.policies

    return getattr(metaworld.policies, task_spec(task).policy)()


def target_point(env, obs: np.ndarray, task: str) -> np.ndarray:
    return np.array(env._target_pos if task_spec(task).target == "goal" else obs[4:7], dtype=np.float64)


def seven_d(action4: np.ndarray) -> np.ndarray:
    """MetaWorld (dx, dy, dz, grip) -> (dx, dy, dz, 0, 0, 0, grip)."""
    return np.array([action4[0], action4[1], action4[2], 0.0, 0.0, 0.0, action4[3]], dtype=np.float32)


def proprio(obs: np.ndarray) -> np.ndarray:
    return np.array([obs[0], obs[1], obs[2], 0.0, 0.0, 0.0, obs[3]], dtype=np.float32)


SPLITS = ("train", "val", "dev", "test")  # each draws its placements from MT1 benchmarks of its own
PLACEMENTS = 50  # placements of one MT1 benchmark


def placement(seed: int, task: str, split: str, index: int) -> tuple[int, int]:
    """(MT1 benchmark seed, variant) of episode ``index`` of ``split`` (module docstring): block index // 50 of the
    split has its own benchmark, whose placements the block takes in a drawn order, none twice."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    block, slot = divmod(index, PLACEMENTS)
    bench = stable_seed(seed, "metaworld-placements", task, split, block) % 2 ** 31
    return bench, int(np.random.default_rng(bench).permutation(PLACEMENTS)[slot])


def placement_id(env) -> str:
    """A name for the placement an environment is set to: a hash of its object and goal positions."""
    vector = np.round(np.asarray(env._last_rand_vec, dtype=np.float64), 6) + 0.0  # + 0.0: no negative zeros
    return hashlib.sha256(vector.tobytes()).hexdigest()[:16]


def episode_seeds(seed: int, task: str, index: int, split: str = "train") -> tuple[int, int, int, int]:
    """(MT1 benchmark seed, placement variant, reset seed, instruction choice) of episode ``index`` of ``split``."""
    def draw(what: str) -> int:
        return stable_seed(seed, "metaworld", task, split, index, what)

    return (*placement(seed, task, split, index), draw("reset") % 2 ** 31, draw("instruction"))


def episode_name(task: str, index: int, split: str = "train") -> str:
    """``<task>-<index>`` for training episodes, ``<task>-<split>-<index>`` for the others (keys stay unique)."""
    return f"{task}-{index:06d}" if split == "train" else f"{task}-{split}-{index:06d}"


def record_episode(task: str, index: int, seed: int, settings: RecordSettings, split: str = "train"
                   ) -> tuple[Episode, Episode]:
    """Run the scripted expert for ``settings.frames`` frames on episode ``index`` of ``split``; returns (robot
    episode, human episode)."""
    spec = task_spec(task)
    bench, variant, reset_seed, pick = episode_seeds(seed, task, index, split)
    env = make_env(task, bench, variant)
    where = placement_id(env)
    policy = scripted_policy(task)
    obs, _ = env.reset(seed=reset_seed)
    cameras = {ROBOT: settings.robot_camera, HUMAN: settings.human_camera}
    recorder = Recorder(env, list(cameras.values()), settings.height, settings.width)
    frames = {kind: [] for kind in cameras}
    annotations = {kind: [] for kind in cameras}
    states, actions, success = [], [], None
    try:
        for n in range(settings.frames):
            target = target_point(env, obs, task)
            points = [target]
            if np.linalg.norm(env.tcp_center - target) < settings.contact_distance:
                points.append(np.array(env.tcp_center, dtype=np.float64))
            for kind, camera in cameras.items():
                frames[kind].append(recorder.rgb(camera))
                seen = recorder.unoccluded(camera, np.stack(points), settings.occlusion_margin)
                annotations[kind].append(annotate(recorder.cameras[camera], seen, np.stack(points), n))
            action = np.clip(policy.get_action(obs), -1.0, 1.0)
            states.append(proprio(obs))
            actions.append(seven_d(action))
            for _ in range(settings.steps_per_frame):
                obs, _, _, _, info = env.step(action)
                if success is None and info.get("success"):
                    success = n + 1
    finally:
        recorder.close()
        env.close()
    instruction = spec.instructions[pick % len(spec.instructions)]
    meta = {"task": task, "episode_index": index, "split": split, "placement": where, "benchmark_seed": bench,
            "variant": variant, "reset_seed": reset_seed, "steps_per_frame": settings.steps_per_frame,
            "success_frame": success}
    name = episode_name(task, index, split)

    def episode(kind: str) -> Episode:
        camera = recorder.cameras[cameras[kind]]
        extra = {**meta, "camera": camera.name, "camera_rotated": camera.rotated}
        robot = kind == ROBOT
        return Episode(name=f"{name}-{camera.name}", kind=kind, frames=np.stack(frames[kind]), instruction=instruction,
                       fps=settings.fps, dataset=DATASET, embodiment=EMBODIMENT,
                       states=np.stack(states) if robot else None, actions=np.stack(actions) if robot else None,
                       annotations=annotations[kind], meta=extra)

    return episode(ROBOT), episode(HUMAN)
