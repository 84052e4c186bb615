"""Process-wide XLA settings that must be in place before jax is first imported.

XLA's CPU fusion emitters make MJX kinematics of a chain deeper than ~6 hinges extremely slow
(a 9-joint rail robot: 4.7 s per mjx.step at batch 8 with them, 5 ms without; see DESIGN.md).
The flag only affects the CPU backend, so it is harmless where a GPU runs the work -- but only
XLA builds that still have it accept it: jaxlib 0.11 (seen with 0.11.2 on the GPU machine)
aborts at start-up with "Unknown flag in XLA_FLAGS: --xla_cpu_use_fusion_emitters=false", so the
flag is set only for the jaxlib versions known to have it.

JAXACT_COMPILATION_CACHE=DIR turns on JAX's persistent compilation cache in every process that
imports jaxact or sims (a CLI run as a subprocess too), so a program compiled once -- by a test,
a benchmark's warm phase or an earlier run -- is loaded, not compiled again (minutes on CPU).
"""

import importlib.metadata
import os
import sys
import warnings

FLAG_NAME = "xla_cpu_use_fusion_emitters"
CPU_FLAG = f"--{FLAG_NAME}=false"
LAST_JAXLIB_WITH_FLAG = (0, 10)  # major, minor


def _jaxlib_version() -> tuple[int, int] | None:
    try:
        parts = importlib.metadata.version("jaxlib").split(".")
        return int(parts[0]), int(parts[1])
    except (importlib.metadata.PackageNotFoundError, ValueError, IndexError):
        return None


def cpu_flags() -> str:
    """The XLA_FLAGS entry to add on this install ("" where XLA no longer knows the flag)."""
    version = _jaxlib_version()
    return CPU_FLAG if version is not None and version <= LAST_JAXLIB_WITH_FLAG else ""


CACHE_ENV = "JAXACT_COMPILATION_CACHE"
# JAX's own thresholds for what the cache keeps, with the values we use: every program worth
# caching on CPU compiles in more than half a second, and small entries are cached too.
CACHE_THRESHOLDS = {"jax_persistent_cache_min_compile_time_secs": 0.5,
                    "jax_persistent_cache_min_entry_size_bytes": 0}


def use_compilation_cache() -> None:
    """Point JAX's persistent compilation cache at $JAXACT_COMPILATION_CACHE (if set): through
    JAX's environment variables before jax is imported, through jax.config after."""
    cache = os.environ.get(CACHE_ENV)
    if not cache:
        return
    values = {"jax_compilation_cache_dir": cache, **CACHE_THRESHOLDS}
    jax = sys.modules.get("jax")  # None where a numpy-only process has blocked it
    if jax is not None:
        for name, value in values.items():
            jax.config.update(name, value)
    else:
        for name, value in values.items():
            os.environ.setdefault(name.upper(), str(value))


def configure() -> None:
    use_compilation_cache()
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = cpu_flags()
    if not wanted or FLAG_NAME in flags:
        return
    if "jax" in sys.modules:
        warnings.warn(
            "jax was imported before jaxact/sims could set XLA_FLAGS="
            f"{CPU_FLAG}; MJX on CPU may be ~1000x slower. Import jaxact or sims first, "
            "or export the flag.",
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + wanted).strip()
