"""Process-wide XLA settings that must be in place before jax is first imported.

XLA's CPU fusion emitters make MJX kinematics of a chain deeper than ~6 hinges extremely slow
(a 9-joint rail robot: 4.7 s per mjx.step at batch 8 with them, 5 ms without; see DESIGN.md).
The flag only affects the CPU backend, so it is harmless where a GPU runs the work.
"""

import os
import sys
import warnings

CPU_FLAG = "--xla_cpu_use_fusion_emitters=false"


def configure() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" in flags:
        return
    if "jax" in sys.modules:
        warnings.warn(
            "jax was imported before jaxact/sims could set XLA_FLAGS="
            f"{CPU_FLAG}; MJX on CPU may be ~1000x slower. Import jaxact or sims first, "
            "or export the flag.",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + CPU_FLAG).strip()
