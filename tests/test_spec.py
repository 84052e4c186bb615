import pytest

from jaxact.spec import GHOST, RobotSpec


def test_ghost_spec_round_trips_and_has_the_papers_layout():
    assert GHOST.state_dim == 10 and GHOST.rail_dims == (0, 1) and GHOST.fps == 50
    assert GHOST.cameras == ("head_left", "head_right", "wrist") and GHOST.ft_dim == 6
    assert RobotSpec.from_json(GHOST.to_json()) == GHOST


def test_bad_specs_are_clear_errors():
    with pytest.raises(ValueError, match=r"rail dims \[3\] out of range for a 2-D state"):
        RobotSpec(joint_names=("a", "b"), rail_dims=(3,), cameras=(), fps=50)
    with pytest.raises(ValueError, match="unique"):
        RobotSpec(joint_names=("a", "a"), rail_dims=(0,), cameras=(), fps=50)
    with pytest.raises(ValueError, match="missing keys"):
        RobotSpec.from_dict({"joint_names": ["a"]})


def test_cpu_xla_flag_only_where_xla_knows_it(monkeypatch):
    from jaxact import _xla

    # jaxlib 0.11.2 aborts on the flag ("Unknown flag in XLA_FLAGS"); 0.10 needs it for MJX speed.
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: (0, 11))
    assert _xla.cpu_flags() == ""
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: (0, 10))
    assert _xla.cpu_flags() == _xla.CPU_FLAG
    monkeypatch.setattr(_xla, "_jaxlib_version", lambda: None)
    assert _xla.cpu_flags() == ""


def test_this_process_runs_with_the_flag_its_jaxlib_supports():
    import os

    from jaxact import _xla

    flags = os.environ.get("XLA_FLAGS", "")
    assert (_xla.FLAG_NAME in flags) == bool(_xla.cpu_flags())


def test_jaxact_compilation_cache_reaches_a_cli_subprocess(tmp_path):
    """$JAXACT_COMPILATION_CACHE turns JAX's persistent cache on in any process importing jaxact
    (e.g. `python -m jaxact.feedback` run by a test), with the settings tests and CI rely on."""
    import json
    import os
    import subprocess
    import sys

    probe = ("import json, jaxact, jax; c = jax.config; print(json.dumps(["
             "c.jax_compilation_cache_dir, c.jax_persistent_cache_min_compile_time_secs, "
             "c.jax_persistent_cache_min_entry_size_bytes]))")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    out = subprocess.run([sys.executable, "-c", probe],
                         env={**env, "JAXACT_COMPILATION_CACHE": str(tmp_path)},
                         capture_output=True, text=True, check=True).stdout
    assert json.loads(out.splitlines()[-1]) == [str(tmp_path), 0.5, 0]
    env.pop("JAXACT_COMPILATION_CACHE", None)
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True,
                         check=True).stdout
    assert json.loads(out.splitlines()[-1])[0] is None
