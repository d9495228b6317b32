"""LeRobot datasets (v3) in and out, through the `lerobot` package's own API.

A LeRobot dataset has one rate (`fps`); ours have three. Export writes one frame
per control step:

- `observation.image`: the newest image at or before the frame, with
  `observation.camera_fresh` (1 where an image was taken at this frame) and
  `observation.camera_age` (seconds since it was taken; 0 with no image yet);
- `observation.high_rate`: the step's high-rate samples `[N + 1, C]`, from the one
  at the frame's own time to the one at the next frame's (each boundary sample
  stands in two frames, so every frame holds its whole interval), with
  `observation.high_rate_t`, their times relative to the frame (float64);
- `observation.state`: the sample at the frame's own time, the one state per
  frame that LeRobot's policies (ACT, Diffusion Policy) read;
- `action` and, where the store has rewards, `next.reward`.

Import takes any LeRobot dataset in a local directory: the user names the image
feature and its rate (every k-th frame, or the frames a freshness feature marks), the
state features that form the high-rate stream, and the action feature. A 2-D state
feature with its `_t` companion (our export) gives back every sample; a 1-D one
(the usual `observation.state`) is one sample per frame, so the last frame only
closes the step before it and its action is not kept.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from infuser.core.actions import ActionSpec
from infuser.core.streams import Episode, Stream
from infuser.sim.data import dataset

try:
    # The datasets and hub libraries look for the network unless told not to; a
    # dataset in a local directory needs none.
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
except ImportError as e:  # pragma: no cover - depends on the environment
    raise ImportError(
        "LeRobot interoperability needs the [lerobot] extra, which lives in its own "
        "environment (`make lerobot`, then `.venv-lerobot/bin/infuser ...`): "
        f"{e}"
    ) from e

IMAGE = "observation.image"
# LeRobot takes any feature whose key contains "image" for a picture.
VALID = "observation.camera_fresh"
AGE = "observation.camera_age"
HIGH_RATE = "observation.high_rate"
HIGH_RATE_T = f"{HIGH_RATE}_t"
STATE = "observation.state"
ACTION = "action"
REWARD = "next.reward"
_ACTION_NAME = re.compile(r"^(continuous|binary)_\d+$")


class LeRobotError(ValueError):
    """A LeRobot dataset, or a choice of its features, that cannot be converted."""


def fps_of(control_dt: float) -> int:
    """LeRobot's integer frame rate for a control period."""
    fps = round(1.0 / control_dt)
    if fps < 1 or abs(fps * control_dt - 1.0) > 1e-6:
        raise LeRobotError(
            f"LeRobot needs an integer frame rate; the control period {control_dt} s "
            f"is {1.0 / control_dt:.6g} Hz."
        )
    return fps


def _features(ep: Episode, spec: ActionSpec, rewards: bool) -> dict[str, Any]:
    n, c = ep.samples_per_step + 1, ep.sensor_values().shape[1]
    feats: dict[str, Any] = {
        IMAGE: {
            "dtype": "image",
            "shape": tuple(ep.images.values.shape[1:]),
            "names": ["height", "width", "channels"],
        },
        VALID: {"dtype": "float32", "shape": (1,), "names": None},
        AGE: {"dtype": "float32", "shape": (1,), "names": None},
        HIGH_RATE: {"dtype": "float32", "shape": (n, c), "names": None},
        HIGH_RATE_T: {"dtype": "float64", "shape": (n,), "names": None},
        STATE: {"dtype": "float32", "shape": (c,), "names": None},
        ACTION: {
            "dtype": "float32",
            "shape": (spec.dim,),
            "names": [f"continuous_{j}" for j in range(spec.continuous)]
            + [f"binary_{j}" for j in range(spec.binary)],
        },
    }
    if rewards:
        feats[REWARD] = {"dtype": "float32", "shape": (1,), "names": None}
    return feats


def export_lerobot(
    data: str | Path,
    out: str | Path,
    *,
    repo_id: str = "infuser/export",
    task: str | None = None,
) -> dict[str, Any]:
    """Write the store at `data` as a LeRobot dataset at `out` (which must not
    exist); what was written."""
    out = Path(out)
    if out.exists():
        raise LeRobotError(f"{out} exists; export writes a new dataset.")
    meta = dataset.metadata(data)
    indices = dataset.complete_indices(data)
    if not indices:
        raise LeRobotError(f"Dataset {data} has no complete episodes.")
    first, extras = dataset.read_episode(data, indices[0])
    # Stores collected before the field were all continuous.
    spec = ActionSpec(
        **meta.get(
            "action",
            {"continuous": first.actions.values.reshape(first.num_steps, -1).shape[1]},
        )
    )
    fps = fps_of(first.control_dt)
    has_reward = extras["reward"] is not None
    ds = LeRobotDataset.create(
        repo_id,
        fps,
        _features(first, spec, has_reward),
        root=out,
        robot_type=f"infuser-{meta.get('env') or 'dataset'}",
        use_videos=False,
    )
    task = task or f"infuser {meta.get('env') or 'dataset'}"
    frames = 0
    try:
        for i in indices:
            ep, extras = dataset.read_episode(data, i)
            if (
                fps_of(ep.control_dt) != fps
                or ep.samples_per_step != first.samples_per_step
            ):
                raise LeRobotError(
                    f"Episode {i} of {data} runs at another rate than episode "
                    f"{indices[0]}; a LeRobot dataset has one."
                )
            for frame in _frames(ep, extras["reward"]):
                ds.add_frame({**frame, "task": task})
            ds.save_episode()
            frames += ep.num_steps
    except BaseException:
        # The directory is new: a failed export leaves nothing half-written.
        ds.finalize()
        shutil.rmtree(out, ignore_errors=True)
        raise
    ds.finalize()
    return {"episodes": len(indices), "frames": frames, "fps": fps}


def _frames(ep: Episode, rewards: np.ndarray | None):
    """One LeRobot frame per control step of `ep`."""
    dt, n = ep.control_dt, ep.samples_per_step
    x, xt = ep.sensor_values(), ep.sensor_t
    # LeRobot times frame i at i / fps.
    late = np.abs(ep.actions.t - ep.actions.t[0] - np.arange(ep.num_steps) * dt)
    if late.max() > 1e-9:
        raise LeRobotError(
            f"Actions are not one per control period ({dt} s): off by up to "
            f"{late.max():.3g} s; a LeRobot dataset times frame i at i / fps."
        )
    steps = ep.image_steps()
    actions = np.asarray(ep.actions.values, np.float32).reshape(ep.num_steps, -1)
    blank = np.zeros_like(ep.images.values[0])
    for i in range(ep.num_steps):
        k = int(np.searchsorted(steps, i, side="right")) - 1
        image = ep.images.values[k] if k >= 0 else blank
        frame = {
            IMAGE: image,
            VALID: np.array([k >= 0 and steps[k] == i], np.float32),
            AGE: np.array([(i - steps[k]) * dt if k >= 0 else 0.0], np.float32),
            HIGH_RATE: x[i * n : (i + 1) * n + 1].astype(np.float32),
            HIGH_RATE_T: xt[i * n : (i + 1) * n + 1] - ep.actions.t[i],
            STATE: x[i * n].astype(np.float32),
            ACTION: actions[i],
        }
        if rewards is not None:
            frame[REWARD] = np.array([rewards[i]], np.float32)
        yield frame


@dataclasses.dataclass(frozen=True)
class ImportChoice:
    """Which LeRobot features form the multi-rate episode.

    `image_every`: an image every k-th frame from the first; None: the frames that
    `fresh_key` marks, or every frame where the dataset has no such feature."""

    image_key: str = IMAGE
    fresh_key: str = VALID
    state_keys: tuple[str, ...] = (HIGH_RATE,)
    action_key: str = ACTION
    image_every: int | None = None
    binary: int | None = None  # binary action dims (None: from the feature names)

    def __post_init__(self) -> None:
        if not self.state_keys:
            raise LeRobotError(
                "Name at least one state feature for the high-rate stream."
            )
        if self.image_every is not None and self.image_every < 1:
            raise LeRobotError(f"image_every must be >= 1, got {self.image_every}.")


def import_lerobot(
    repo_dir: str | Path, out: str | Path, choice: ImportChoice = ImportChoice()
) -> dict[str, Any]:
    """Read the LeRobot dataset in `repo_dir` into a new store at `out`; what was
    written."""
    repo_dir, out = Path(repo_dir), Path(out)
    if not (repo_dir / "meta" / "info.json").is_file():
        raise LeRobotError(f"No LeRobot dataset at {repo_dir} (no meta/info.json).")
    if out.exists():
        raise LeRobotError(f"{out} exists; import writes a new dataset.")
    ds = LeRobotDataset(f"local/{repo_dir.name}", root=repo_dir)
    feats = ds.meta.features
    _check_choice(choice, feats)
    spec = _action_spec(feats[choice.action_key], choice.binary)
    fps = int(ds.meta.fps)
    meta = {
        "env": None,
        "source": {"format": "lerobot", "repo_dir": str(repo_dir), "fps": fps},
        "choice": dataclasses.asdict(choice),
        "action": dataclasses.asdict(spec),
    }
    dataset.create_or_open(out, meta)
    # Every column but the images, which only the kept frames decode; as Python
    # values, since the numpy format reads float64 columns back as float32.
    cols = [c for c in ds.hf_dataset.column_names if c != choice.image_key]
    table = ds.hf_dataset.select_columns(cols).with_format(None)
    bounds = ds.meta.episodes
    steps = 0
    try:
        for e in range(ds.meta.total_episodes):
            a = int(bounds[e]["dataset_from_index"])
            b = int(bounds[e]["dataset_to_index"])
            ep, rewards = _episode(ds, table, a, b, fps, choice)
            dataset.write_episode(
                out, e, ep, rewards=rewards, privileged={}, attrs={"lerobot_episode": e}
            )
            steps += ep.num_steps
    except BaseException:
        # The store is new: a failed import leaves no partial store to train on.
        shutil.rmtree(out, ignore_errors=True)
        raise
    return {"episodes": ds.meta.total_episodes, "control_steps": steps}


def _check_choice(choice: ImportChoice, feats: dict[str, Any]) -> None:
    keys = [choice.image_key, *choice.state_keys, choice.action_key]
    missing = [k for k in keys if k not in feats]
    if missing:
        raise LeRobotError(
            f"Features {missing} not in the dataset; it has {', '.join(sorted(feats))}."
        )
    if feats[choice.image_key]["dtype"] not in ("image", "video"):
        raise LeRobotError(
            f"{choice.image_key} is a {feats[choice.image_key]['dtype']} feature, "
            "not an image or video."
        )
    for k in choice.state_keys:
        shape = tuple(feats[k]["shape"])
        if len(shape) == 2 and f"{k}_t" not in feats:
            raise LeRobotError(
                f"{k} holds several samples per frame ({shape}) but no {k}_t with "
                "their times."
            )
        if len(shape) not in (1, 2):
            raise LeRobotError(f"{k} has shape {shape}; expected [C] or [N + 1, C].")
    if len({len(feats[k]["shape"]) for k in choice.state_keys}) > 1:
        raise LeRobotError(
            "The high-rate features mix per-frame and per-sample layouts: "
            f"{[(k, feats[k]['shape']) for k in choice.state_keys]}."
        )


def _action_spec(feat: dict[str, Any], binary: int | None) -> ActionSpec:
    dim = int(np.prod(feat["shape"]))
    if binary is None:
        names = feat.get("names") or []
        named = isinstance(names, list) and all(
            isinstance(s, str) and _ACTION_NAME.match(s) for s in names
        )
        binary = sum(s.startswith("binary_") for s in names) if named else 0
    if not 0 <= binary <= dim:
        raise LeRobotError(f"{binary} binary action dims of {dim}.")
    return ActionSpec(dim - binary, binary)


def _episode(
    ds: Any, table: Any, a: int, b: int, fps: int, choice: ImportChoice
) -> tuple[Episode, np.ndarray]:
    rows = table[a:b]
    k = b - a
    frame_index = np.asarray(rows["frame_index"], np.int64)
    t = frame_index / fps
    actions = np.asarray(rows[choice.action_key], np.float32).reshape(k, -1)
    states = [np.asarray(rows[s], np.float64) for s in choice.state_keys]
    rewards = (
        np.asarray(rows[REWARD], np.float32).reshape(k)
        if REWARD in rows
        else np.zeros(k, np.float32)
    )
    if states[0].ndim == 3:  # [frames, N + 1, C] with times: every sample back
        rel = np.asarray(rows[f"{choice.state_keys[0]}_t"], np.float64)
        xt = np.concatenate([rel[0] + t[0], (rel[1:, 1:] + t[1:, None]).ravel()])
        x = np.concatenate(
            [np.concatenate([s[0], s[1:, 1:].reshape(-1, s.shape[2])]) for s in states],
            axis=1,
        )
    else:  # one sample per frame: the last frame closes the step before it
        if k < 2:
            raise LeRobotError(f"Frames {a}..{b}: a one-frame episode has no step.")
        xt, x = t, np.concatenate([s.reshape(k, -1) for s in states], axis=1)
        actions, rewards, k = actions[:-1], rewards[:-1], k - 1
    image_frames = _image_frames(rows, k, choice)
    images = np.stack([_image(ds, a + int(i), choice.image_key) for i in image_frames])
    try:
        ep = Episode(
            images=Stream(t[image_frames], images, "image"),
            sensors={"x": Stream(xt, x.astype(np.float32), "x")},
            actions=Stream(t[:k], actions, "action"),
            control_dt=1.0 / fps,
        )
    except ValueError as e:
        raise LeRobotError(f"Frames {a}..{b} do not form an episode: {e}") from None
    return ep, rewards


def _image_frames(rows: dict[str, Any], k: int, choice: ImportChoice) -> np.ndarray:
    """The frames (< k, the kept control steps) whose image enters the stream."""
    if choice.image_every is not None:
        frames = np.arange(0, k, choice.image_every)
    elif choice.fresh_key in rows:
        valid = np.asarray(rows[choice.fresh_key], np.float32).reshape(-1)[:k]
        frames = np.flatnonzero(valid > 0.5)
    else:
        frames = np.arange(k)
    if frames.size == 0:
        raise LeRobotError("An episode has no image among its kept frames.")
    return frames


def _image(ds: Any, index: int, key: str) -> np.ndarray:
    """Frame `index`'s image as uint8 HWC: LeRobot gives float CHW in [0, 1],
    decoded from PNG or video."""
    chw = ds[index][key].numpy()
    return np.round(np.moveaxis(chw, 0, -1) * 255.0).clip(0, 255).astype(np.uint8)
