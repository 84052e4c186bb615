"""`python -m jaxact.datasets COMMAND ...`: import, export, validate and describe datasets.

    import-lerobot SRC DST [--rail-dims 0,1] [--cameras a,b] [--ft-key K] [--image-size H,W]
                   [--state-key observation.state] [--action-key action]
    import-hdf5    SRC DST --rail-dims 0,1 [--fps 50] [--joint-names ...] [--image-size H,W]
    export-lerobot SRC DST [--task TEXT] [--crf 18]
    validate       DIR
    info           DIR
"""

from __future__ import annotations

import argparse
import json
import sys


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.split(",") if v.strip() != "")
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")


def _size(text: str) -> tuple[int, int]:
    v = _ints(text)
    if len(v) != 2 or min(v) < 1:
        raise argparse.ArgumentTypeError(f"expected H,W (two positive integers), got {text!r}")
    return v  # type: ignore[return-value]


def _names(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _number(cast, ok, expected: str):
    """An argparse type: `cast(text)` where `ok` of it holds, else 'expected EXPECTED, got TEXT'."""
    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return v

    return parse


_positive_int = _number(int, lambda v: v >= 1, "a positive integer")
_crf = _number(int, lambda v: 0 <= v <= 51, "an H.264 quality 0..51")
_positive_float = _number(float, lambda v: 0 < v < 1e6, "a positive number")  # refuses nan, inf


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line on stderr (exit 2): the message names the flag and what it
    expected; --help still shows the full usage."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def main(argv=None) -> int:
    p = _Parser(prog="python -m jaxact.datasets", description=__doc__,
                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)

    lr = sub.add_parser("import-lerobot", help="LeRobot v3.0 directory -> native dataset")
    lr.add_argument("src")
    lr.add_argument("dst")
    lr.add_argument("--rail-dims", type=_ints, default=None,
                    help="state dims that are rails, e.g. 0,1 (read from a jaxact export if absent)")
    lr.add_argument("--cameras", type=_names, default=None, help="camera names to keep")
    lr.add_argument("--ft-key", default=None, help="feature holding the 6-D wrist F/T")
    lr.add_argument("--state-key", default="observation.state")
    lr.add_argument("--action-key", default="action")
    lr.add_argument("--image-size", type=_size, default=None, help="resize frames to H,W")
    lr.add_argument("--overwrite", action="store_true")

    h5 = sub.add_parser("import-hdf5", help="folder of ALOHA episode_N.hdf5 -> native dataset")
    h5.add_argument("src")
    h5.add_argument("dst")
    h5.add_argument("--rail-dims", type=_ints, required=True, help="state dims that are rails")
    h5.add_argument("--fps", type=_positive_float, default=50.0)
    h5.add_argument("--joint-names", type=_names, default=None)
    h5.add_argument("--cameras", type=_names, default=None)
    h5.add_argument("--image-size", type=_size, default=None)
    h5.add_argument("--overwrite", action="store_true")

    ex = sub.add_parser("export-lerobot", help="native dataset -> LeRobot v3.0 directory")
    ex.add_argument("src")
    ex.add_argument("dst")
    ex.add_argument("--task", default="", help="task description stored in tasks.parquet")
    ex.add_argument("--crf", type=_crf, default=18, help="H.264 quality 0..51 (lower = better)")
    ex.add_argument("--frames-per-file", type=_positive_int, default=50_000)
    ex.add_argument("--overwrite", action="store_true")

    for name in ("validate", "info"):
        q = sub.add_parser(name)
        q.add_argument("dir")

    a = p.parse_args(argv)
    try:
        if a.cmd == "import-lerobot":
            from jaxact.datasets.lerobot import import_lerobot

            ds = import_lerobot(a.src, a.dst, a.rail_dims, cameras=a.cameras, ft_key=a.ft_key,
                                image_size=a.image_size, overwrite=a.overwrite,
                                state_key=a.state_key, action_key=a.action_key)
            print(ds)
        elif a.cmd == "import-hdf5":
            from jaxact.datasets.hdf5 import import_hdf5

            ds = import_hdf5(a.src, a.dst, a.rail_dims, fps=a.fps, joint_names=a.joint_names,
                             cameras=a.cameras, image_size=a.image_size, overwrite=a.overwrite)
            print(ds)
        elif a.cmd == "export-lerobot":
            from jaxact.datasets.lerobot import export_lerobot

            print(export_lerobot(a.src, a.dst, task=a.task, crf=a.crf,
                                 frames_per_file=a.frames_per_file, overwrite=a.overwrite))
        elif a.cmd == "validate":
            from jaxact.datasets.format import validate_dataset

            print(f"ok: {validate_dataset(a.dir)}")
        elif a.cmd == "info":
            from jaxact.datasets.format import open_dataset

            ds = open_dataset(a.dir)
            lengths = ds.episode_lengths
            print(json.dumps({
                "path": str(ds.root), "version": ds.version, "source": ds.meta.get("source"),
                "episodes": ds.num_episodes, "frames": ds.num_frames, "fps": ds.fps,
                "spec": ds.spec.to_dict(), "image_shape": ds.image_shape,
                "images_stored": ds.stores_images, "sim_keys": list(ds.sim_keys),
                "episode_length": {"min": int(lengths.min()), "mean": float(lengths.mean()),
                                   "max": int(lengths.max())},
            }, indent=1))
    except ValueError as e:  # bad input: the message names the file / key / flag
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"error: {a.cmd} needs {e.name or 'a missing package'} (pip install -e "
              f"'.[import]'): {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the machine, not the input: disk full, permissions
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
