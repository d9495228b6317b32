"""`infuser export lerobot` and `infuser import lerobot`: LeRobot datasets."""

from __future__ import annotations

from typing import Any

from infuser.cli.common import console


def _lerobot() -> Any:
    """The LeRobot converters, imported only when asked for: the extra lives in an
    environment of its own and imports PyTorch."""
    try:
        from infuser.sim.data import lerobot
    except ImportError as e:
        raise SystemExit(str(e)) from None
    return lerobot


def cmd_export_lerobot(args) -> dict[str, Any]:
    stats = _lerobot().export_lerobot(
        args.data, args.out, repo_id=args.repo_id, task=args.task
    )
    console.print(
        f"wrote {stats['episodes']} episodes ({stats['frames']} frames at "
        f"{stats['fps']} fps) to {args.out}"
    )
    return stats


def cmd_import_lerobot(args) -> dict[str, Any]:
    lr = _lerobot()
    choice = lr.ImportChoice(
        image_key=args.image_key,
        state_keys=tuple(k.strip() for k in args.state_keys.split(",") if k.strip()),
        action_key=args.action_key,
        image_every=args.image_every,
        binary=args.binary,
    )
    stats = lr.import_lerobot(args.repo_dir, args.out, choice)
    console.print(
        f"wrote {stats['episodes']} episodes ({stats['control_steps']} control steps) "
        f"to {args.out}"
    )
    return stats


def _add_lerobot(sub: Any) -> None:
    ex = sub.add_parser("export", help="write a dataset in another format")
    e = ex.add_subparsers(dest="export_format", required=True).add_parser(
        "lerobot", help="a LeRobotDataset (v3), one frame per control step"
    )
    e.add_argument("--data", required=True, help="dataset written by `collect`")
    e.add_argument("--out", required=True, help="a new directory")
    e.add_argument("--repo-id", default="infuser/export")
    e.add_argument("--task", default=None, help="the frames' task text")
    e.set_defaults(func=cmd_export_lerobot)
    im = sub.add_parser("import", help="read a dataset of another format")
    i = im.add_subparsers(dest="import_format", required=True).add_parser(
        "lerobot", help="a LeRobotDataset (v3) in a local directory"
    )
    i.add_argument("--repo-dir", required=True)
    i.add_argument("--out", required=True, help="a new dataset directory")
    i.add_argument("--image-key", default="observation.image")
    i.add_argument(
        "--image-every",
        type=int,
        default=None,
        help="an image every k-th frame (default: the frames observation.camera_fresh "
        "marks, or every frame)",
    )
    i.add_argument(
        "--state-keys",
        default="observation.high_rate",
        help="comma-separated features that form the high-rate stream",
    )
    i.add_argument("--action-key", default="action")
    i.add_argument(
        "--binary",
        type=int,
        default=None,
        help="binary action dims, the last ones (default: from the action's names)",
    )
    i.set_defaults(func=cmd_import_lerobot)


def add_parser(sub: Any) -> None:
    _add_lerobot(sub)
