"""Exit 1, naming them, when pyproject's core dependencies are not all installed (run on the
device host after the carried wheels are unpacked, before anything is started: a missing one
otherwise surfaces minutes into a job, as tensorboardX did on 2026-12-15).

    PYTHONPATH=/tmp/site python3 benchmarks/device_deps.py
"""

import importlib.util
import pathlib
import re
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
# Distribution -> the module it provides, where they differ. By module, not distribution: the
# device's mujoco comes as the mujoco-core wheel, which provides `mujoco` under another name.
MODULES = {"orbax-checkpoint": "orbax.checkpoint", "mujoco-mjx": "mujoco.mjx"}


def missing() -> list[str]:
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = [re.split(r"[<>=!~;\[ ]", d, maxsplit=1)[0] for d in deps]
    out = []
    for name in names:
        module = MODULES.get(name, name.replace("-", "_"))
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:  # its parent package is missing
            found = False
        if not found:
            out.append(name)
    return out


if __name__ == "__main__":
    gone = missing()
    if gone:
        print(f"device_deps: not installed here: {', '.join(gone)}; add their wheels to .whl/ "
              f"(bash ../shared/tools/device-wheels.sh {' '.join(gone)}) and carry it",
              file=sys.stderr)
        sys.exit(1)
    print("device_deps: every core dependency of pyproject.toml is installed")
