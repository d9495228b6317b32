"""Multi-rate demonstration datasets in zarr: one array per stream plus its timestamps.

    DIR/zarr.json                      root attributes: format, env, env config, seed
    DIR/episodes/000042/{image,image_t,x,x_t,action,action_t,reward,priv_*}

Each episode is written into a hidden temporary group and renamed into place when
complete, so an interrupted writer never leaves a half episode where a reader looks,
and re-running a collection fills in exactly the missing indices.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import Any, cast

import numpy as np
import zarr

from ..streams import Episode, Stream

FORMAT = "infuser-dataset"
VERSION = 1
_EPISODE = re.compile(r"^\d{6}$")
_STREAMS = ("image", "image_t", "x", "x_t", "action", "action_t")


class DatasetError(ValueError):
    """A dataset directory that is missing, of another format, or inconsistent."""


def _attrs_json(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def create_or_open(path: str | Path, meta: dict[str, Any]) -> Path:
    """Open a dataset for appending, creating it with `meta` if new. An existing
    dataset must have been made with the same `meta` (env, config, seed)."""
    path = Path(path)
    meta = _attrs_json({"format": FORMAT, "version": VERSION, **meta})
    if (path / "zarr.json").exists():
        root = zarr.open_group(str(path), mode="r")
        have = dict(root.attrs)
        if have.get("format") != FORMAT:
            raise DatasetError(f"{path} exists and is not an infuser dataset.")
        diff = {k for k in meta if have.get(k) != meta[k]}
        if diff:
            raise DatasetError(
                f"{path} was collected with other settings ({', '.join(sorted(diff))}"
                f" differ): existing {[have.get(k) for k in sorted(diff)]}, "
                f"requested {[meta[k] for k in sorted(diff)]}. Use another --out."
            )
        return path
    root = zarr.open_group(str(path), mode="w")
    root.attrs.update(meta)
    root.create_group("episodes")
    return path


def complete_indices(path: str | Path) -> list[int]:
    d = Path(path) / "episodes"
    if not d.is_dir():
        return []
    return sorted(int(p.name) for p in d.iterdir() if _EPISODE.match(p.name))


def write_episode(
    path: str | Path,
    index: int,
    episode: Episode,
    *,
    rewards: np.ndarray,
    privileged: dict[str, np.ndarray],
    attrs: dict[str, Any],
) -> None:
    """Write one episode atomically (temporary group, then rename)."""
    path = Path(path)
    final = path / "episodes" / f"{index:06d}"
    if final.exists():
        return
    tmp_name = f".tmp-{index:06d}-{uuid.uuid4().hex[:8]}"
    tmp = path / "episodes" / tmp_name
    try:
        g = zarr.open_group(str(tmp), mode="w")
        img = episode.images.values
        g.create_array("image", data=img, chunks=(1, *img.shape[1:]))
        g.create_array("image_t", data=episode.images.t)
        g.create_array("x", data=episode.sensor_values())
        g.create_array("x_t", data=episode.sensor_t)
        g.create_array("action", data=np.asarray(episode.actions.values, np.float32))
        g.create_array("action_t", data=episode.actions.t)
        g.create_array("reward", data=np.asarray(rewards, np.float32))
        for k, v in privileged.items():
            g.create_array(f"priv_{k}", data=np.asarray(v))
        g.attrs.update(
            _attrs_json(
                {
                    **attrs,
                    "index": index,
                    "num_steps": episode.num_steps,
                    "control_dt": episode.control_dt,
                }
            )
        )
        os.replace(tmp, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def metadata(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    if not (path / "zarr.json").is_file():
        raise DatasetError(f"No dataset at {path} (no zarr.json).")
    try:
        attrs = dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception as e:
        raise DatasetError(f"{path}: unreadable dataset root: {e}") from None
    if attrs.get("format") != FORMAT:
        raise DatasetError(f"{path} is not an infuser dataset.")
    return attrs


def read_episode(path: str | Path, index: int) -> tuple[Episode, dict[str, Any]]:
    """One episode, validated; extras hold rewards, privileged arrays and attrs."""
    where = Path(path) / "episodes" / f"{index:06d}"
    try:
        g = zarr.open_group(str(where), mode="r")
        arrays = {k: np.asarray(a[...]) for k, a in g.arrays()}
        attrs = dict(g.attrs)
    except Exception as e:
        raise DatasetError(f"Episode {index} in {path} is unreadable: {e}") from None
    missing = [k for k in _STREAMS if k not in arrays]
    if missing:
        raise DatasetError(f"Episode {index} in {path} lacks arrays {missing}.")
    if attrs.get("num_steps") != len(arrays["action"]):
        raise DatasetError(
            f"Episode {index} in {path} is inconsistent: attrs say "
            f"{attrs.get('num_steps')} steps, the action array has "
            f"{len(arrays['action'])}."
        )
    try:
        ep = Episode(
            images=Stream(arrays["image_t"], arrays["image"], "image"),
            sensors={"x": Stream(arrays["x_t"], arrays["x"], "x")},
            actions=Stream(arrays["action_t"], arrays["action"], "action"),
            control_dt=float(cast(float, attrs["control_dt"])),
        )
    except (ValueError, KeyError) as e:
        raise DatasetError(f"Episode {index} in {path} is invalid: {e}") from None
    extras = {
        "reward": arrays.get("reward"),
        "privileged": {k[5:]: v for k, v in arrays.items() if k.startswith("priv_")},
        "attrs": attrs,
    }
    return ep, extras


def load_episodes(path: str | Path, limit: int | None = None) -> list[Episode]:
    metadata(path)
    idx = complete_indices(path)
    if not idx:
        raise DatasetError(f"Dataset {path} has no complete episodes.")
    return [read_episode(path, i)[0] for i in idx[:limit]]
