"""Multi-rate demonstration datasets in zarr: one array per stream plus its timestamps.

    DIR/zarr.json                      root attributes: format, env, env config, seed
    DIR/episodes/000042/{image,image_t,x,x_t,action,action_t,reward,priv_*}

Each episode is written into a hidden temporary group and renamed into place when
complete, so an interrupted writer never leaves a half episode where a reader looks,
and re-running a collection fills in exactly the missing indices. Each array's CRC-32
is kept in the episode's attributes and checked on reading: zarr reads a missing
chunk back as its fill value (zeros), so a deleted or damaged chunk file would
otherwise pass silently. Every chunk is written, even all-zero ones, so a chunk that
is absent is always a fault.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import uuid
import zlib
from pathlib import Path
from typing import Any, cast

import numpy as np
import zarr
from zarr.core.sync import sync

from infuser.core.streams import Episode, Stream
from infuser.learn.atomic import write_json_atomic

FORMAT = "infuser-dataset"
VERSION = 1
_EPISODE = re.compile(r"^\d{6}$")
_STREAMS = ("image", "image_t", "x", "x_t", "action", "action_t")
# Beside the root's zarr.json, not in its attributes: zarr rewrites that file in
# place, and a write cut short there would lose the whole store.
DAGGER = "dagger.json"
_DAGGER_ROUND_KEYS = {"source", "beta", "first", "count", "failed"}


class DatasetError(ValueError):
    """A dataset directory that is missing, of another format, or inconsistent."""


def _crc(a: np.ndarray) -> int:
    return zlib.crc32(np.ascontiguousarray(a).data)


def _attrs_json(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


def create_or_open(
    path: str | Path,
    meta: dict[str, Any],
    *,
    config_defaults: dict[str, Any] | None = None,
) -> Path:
    """Open a dataset for appending, creating it with `meta` if new. An existing
    dataset must have been made with the same `meta` (env, config, seed). A field
    of `meta["env_config"]` that an existing store lacks (an option added since it
    was written) matches if it is at its default in `config_defaults`."""
    path = Path(path)
    meta = _attrs_json({"format": FORMAT, "version": VERSION, **meta})
    if (path / "zarr.json").exists():
        root = zarr.open_group(str(path), mode="r")
        have: dict[str, Any] = dict(root.attrs)
        stored = have.get("env_config")
        if isinstance(stored, dict) and config_defaults:
            added = _attrs_json(config_defaults)
            asked = meta.get("env_config", {})
            have["env_config"] = {
                **{k: v for k, v in added.items() if k in asked},
                **stored,
            }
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


def dagger_record(path: str | Path) -> list[dict[str, Any]]:
    """The store's DAgger rounds in order (`dagger.collect_dagger`), each the
    source that drove it, beta, its first index and episode count (the first
    round begins where the expert episodes end, each next one where the last
    ends) and the indices whose rollout failed; empty if it holds none."""
    f = Path(path) / DAGGER
    if not f.exists():
        return []
    try:
        record = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{f}: unreadable DAgger record: {e}") from None
    rounds = record.get("rounds") if isinstance(record, dict) else None
    if (
        not isinstance(rounds, list)
        or not rounds
        or not all(isinstance(r, dict) and set(r) == _DAGGER_ROUND_KEYS for r in rounds)
    ):
        raise DatasetError(
            f'{f}: a DAgger record is {{"rounds": [...]}}, each round with the '
            f"keys {sorted(_DAGGER_ROUND_KEYS)}; got {json.dumps(record)[:200]}."
        )
    return rounds


def write_dagger_record(path: str | Path, rounds: list[dict[str, Any]]) -> None:
    write_json_atomic(Path(path) / DAGGER, {"rounds": rounds})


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
        arrays = {
            "image": img,
            "image_t": episode.images.t,
            "x": episode.sensor_values(),
            "x_t": episode.sensor_t,
            "action": np.asarray(episode.actions.values, np.float32),
            "action_t": episode.actions.t,
            "reward": np.asarray(rewards, np.float32),
            **{f"priv_{k}": np.asarray(v) for k, v in privileged.items()},
        }
        for name, data in arrays.items():
            g.create_array(
                name,
                data=data,
                chunks=(1, *img.shape[1:]) if name == "image" else "auto",
                config={"write_empty_chunks": True},
            )
        g.attrs.update(
            _attrs_json(
                {
                    **attrs,
                    "index": index,
                    "num_steps": episode.num_steps,
                    "control_dt": episode.control_dt,
                    "crc32": {k: _crc(v) for k, v in arrays.items()},
                }
            )
        )
        os.replace(tmp, final)
    except OSError as e:
        raise OSError(
            e.errno,
            f"{e.strerror}: writing episode {index} to {path} failed; the episodes "
            "already written are intact, and re-running the collection resumes "
            "with this one",
        ) from e
    finally:
        if tmp.exists():
            sync(_zarr_writes_settled())
            shutil.rmtree(tmp, ignore_errors=True)


async def _zarr_writes_settled() -> None:
    """Wait, on zarr's event loop, for the chunk writes still under way there.

    zarr writes an array's chunks concurrently and raises as soon as one fails,
    leaving the others running: removed before they finish, the temporary group
    would be recreated by the late ones and left behind."""
    me = asyncio.current_task()
    others = [t for t in asyncio.all_tasks() if t is not me]
    await asyncio.gather(*others, return_exceptions=True)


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
        handles = dict(g.arrays())
        arrays = {k: np.asarray(a[...]) for k, a in handles.items()}
        attrs = dict(g.attrs)
    except Exception as e:
        raise DatasetError(f"Episode {index} in {path} is unreadable: {e}") from None
    missing = [k for k in _STREAMS if k not in arrays]
    if missing:
        raise DatasetError(f"Episode {index} in {path} lacks arrays {missing}.")
    crcs = attrs.get("crc32")
    for name, a in handles.items():
        if isinstance(crcs, dict):
            if name not in crcs:
                raise DatasetError(
                    f"Episode {index} in {path}: array {name!r} has no checksum in "
                    "the episode's attributes; the episode was altered after writing."
                )
            intact = _crc(arrays[name]) == crcs[name]
        elif name in _STREAMS:
            # Written before checksums: zarr skipped all-zero chunks then, but no
            # stream array can be all zeros over a whole chunk.
            intact = a.nchunks_initialized == a.nchunks
        else:
            continue
        if not intact:
            raise DatasetError(
                f"Episode {index} in {path}: array {name!r} does not match what was "
                f"written ({a.nchunks - a.nchunks_initialized} of {a.nchunks} chunk "
                "files missing, or a chunk damaged). Delete the episode's directory "
                "and re-run the collection to rewrite it."
            )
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
            privileged={k[5:]: v for k, v in arrays.items() if k.startswith("priv_")},
        )
    except (ValueError, KeyError) as e:
        raise DatasetError(f"Episode {index} in {path} is invalid: {e}") from None
    extras = {
        "reward": arrays.get("reward"),
        "privileged": ep.privileged,
        "attrs": attrs,
    }
    return ep, extras


def load_episodes(path: str | Path, limit: int | None = None) -> list[Episode]:
    metadata(path)
    idx = complete_indices(path)
    if not idx:
        raise DatasetError(f"Dataset {path} has no complete episodes.")
    return [read_episode(path, i)[0] for i in idx[:limit]]
