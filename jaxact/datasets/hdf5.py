"""ALOHA-style HDF5 import: one `episode_N.hdf5` per episode.

    /observations/qpos            (T, D) joint positions          -> state
    /action                       (T, D) target joint positions   -> action
    /observations/images/{cam}    (T, H, W, 3) uint8              -> images/{cam}
    /observations/ft or /observations/force_torque  (T, 6), optional -> ft

ALOHA records no rate; pass `fps` (default 50, the ALOHA control rate). Files stored with
ALOHA's JPEG compression (`compress` attribute, 1-D encoded rows) are refused with a clear error.
"""

from __future__ import annotations

import contextlib
import re
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxact.datasets import format as F
from jaxact.datasets import validate as V
from jaxact.datasets.importing import claim_destination, write_import
from jaxact.spec import RobotSpec

FT_PATHS = ("/observations/ft", "/observations/force_torque", "/observations/wrench")


def _episode_files(src: Path) -> list[Path]:
    if not src.is_dir():
        raise ValueError(f"{src}: not a directory of episode_N.hdf5 files")
    files = []
    for f in src.glob("episode_*.hdf5"):
        m = re.fullmatch(r"episode_(\d+)\.hdf5", f.name)
        if m:
            files.append((int(m.group(1)), f))
    if not files:
        raise ValueError(f"{src}: no episode_N.hdf5 files (empty dataset)")
    return [f for _, f in sorted(files)]


def _resize(images: np.ndarray, hw) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, h, w, 3) uint8, area-averaged (antialiased) bilinear.

    The same filter as the chain's `jaxact.transforms.resize_images`, but not its arithmetic:
    that one sums float32 weights built in float64, jax.image.resize builds and sums them its
    own way, and the last-bit differences round some pixels to the neighbouring level (1 of
    432 values for 12x16 -> 6x8, 82 of 451584 for 480x640 -> 224x224, never by more than 1).
    Imported pixels must not change, so the importer keeps jax.image.resize.
    """
    if hw is None or tuple(images.shape[1:3]) == tuple(hw):
        return images
    import jaxact  # noqa: F401
    import jax

    out = jax.image.resize(images.astype(np.float32), (images.shape[0], *hw, 3), "linear",
                           antialias=True)
    return np.clip(np.round(np.asarray(out)), 0, 255).astype(np.uint8)


@contextlib.contextmanager
def _open(file: Path):
    """h5py.File, with an unreadable file (truncated, not HDF5) reported by name."""
    import h5py

    try:
        f = h5py.File(file, "r")
    except OSError as e:
        raise ValueError(f"{file}: not a readable HDF5 file ({str(e).splitlines()[0][:200]}); "
                         f"expected an ALOHA episode_N.hdf5") from None
    try:
        yield f
    finally:
        f.close()


def _read(f, path: str, file: Path) -> np.ndarray:
    import h5py

    try:
        present = path in f
    except (OSError, RuntimeError) as e:  # a damaged group table
        raise ValueError(f"{file}, key {path!r}: unreadable ({str(e).splitlines()[0][:200]})") from None
    if not present:
        raise ValueError(f"{file}: missing key {path!r} (expected ALOHA layout: /observations/qpos, "
                         f"/action, /observations/images/<cam>)")
    node = f[path]
    if not isinstance(node, h5py.Dataset):
        raise ValueError(f"{file}, key {path!r}: a {type(node).__name__}, expected an array "
                         f"(HDF5 dataset)")
    try:
        return node[()]
    except (OSError, RuntimeError, TypeError, ValueError) as e:  # truncated chunks, bad filters
        raise ValueError(f"{file}, key {path!r}: unreadable ({str(e).splitlines()[0][:200]}); "
                         f"the file is damaged or truncated") from None


def import_hdf5(
    src,
    dst,
    rail_dims: Sequence[int],
    fps: float = 50.0,
    joint_names: Sequence[str] | None = None,
    cameras: Sequence[str] | None = None,
    image_size: tuple[int, int] | None = None,
    episodes_per_part: int = 64,
    overwrite: bool = False,
) -> F.Dataset:
    """Import a folder of ALOHA episode_N.hdf5 files into a native dataset at `dst`."""
    import h5py  # noqa: F401  (the `import` extra; fail before anything else)

    src, dst = Path(src), Path(dst)
    if not (isinstance(fps, (int, float)) and 0 < float(fps) < 1e6):
        raise ValueError(f"--fps: {fps!r}, expected a positive rate in Hz")
    files = _episode_files(src)
    claim_destination(dst, overwrite)
    with _open(files[0]) as f:
        qpos = _read(f, "/observations/qpos", files[0])
        if qpos.ndim != 2 or qpos.shape[1] < 1:
            raise ValueError(f"{files[0]}, key '/observations/qpos': shape {qpos.shape}, expected (T, D)")
        dim = qpos.shape[1]
        images = f.get("/observations/images")
        cams_here = sorted(images.keys()) if isinstance(images, h5py.Group) else []
        ft_path = next((p for p in FT_PATHS if p in f), None)
    rails = V.check_rail_dims(rail_dims, dim, where="--rail-dims")
    if cameras is None:
        cameras = cams_here
    missing = [c for c in cameras if c not in cams_here]
    if missing:
        raise ValueError(f"{files[0]}: cameras {missing} not under /observations/images (have {cams_here})")
    if joint_names is None:
        joint_names = [f"joint_{i}" for i in range(dim)]
    if len(joint_names) != dim:
        raise ValueError(f"--joint-names: {len(joint_names)} names for a {dim}-D qpos")
    spec = RobotSpec(tuple(joint_names), rails, tuple(cameras), float(fps), has_ft=ft_path is not None)
    dst.parent.mkdir(parents=True, exist_ok=True)

    def episodes():
        for i, file in enumerate(files):
            with _open(file) as f:
                ep = {"state": _read(f, "/observations/qpos", file),
                      "action": _read(f, "/action", file)}
                if ft_path is not None:
                    ep["ft"] = _read(f, ft_path, file)
                if cameras:
                    ep["images"] = {}
                    for cam in cameras:
                        key = f"/observations/images/{cam}"
                        img = _read(f, key, file)
                        if f.attrs.get("compress", False) or img.ndim == 2:
                            raise ValueError(
                                f"{file}, key {key!r}: JPEG-compressed frames (shape {img.shape}); "
                                f"decompress to (T, H, W, 3) uint8 first"
                            )
                        if img.ndim == 4 and img.dtype == np.uint8:
                            img = _resize(img, image_size)
                        ep["images"][cam] = img
                ep["meta"] = {"source_file": file.name, "sim": bool(f.attrs.get("sim", False))}
            names = {"state": "/observations/qpos", "action": "/action", "ft": ft_path,
                     **{f"images/{c}": f"/observations/images/{c}" for c in cameras}}
            yield ep, i, f"{file}: episode {i}", names

    return write_import(dst, episodes(), spec, f"hdf5:{src}", "import-hdf5", episodes_per_part)
