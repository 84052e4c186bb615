"""jaxact.rollout and jaxact.evaluate on CPU: a tiny real checkpoint in the real MJX simulator.

Every test here shares ONE compiled rollout (4 worlds, chunk:4, 12 control steps, arm-shelf
contacts on): a rollout compile costs minutes on a 2-core CPU.
"""

import json

import jaxact  # noqa: F401
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact import evaluate, intervals, policy as policy_lib, rollout

N, STEPS, EXEC = 4, 12, "chunk:4"


@pytest.fixture(scope="module")
def setup(tiny_checkpoint):
    import sims

    pol = policy_lib.load(tiny_checkpoint("eps"), exec=EXEC)
    env = sims.make("bottle_recovery", image_size=None)
    layouts = env.eval_layouts(0, N, split="id")
    ep = rollout.run(pol, env, layouts, jax.random.PRNGKey(7), steps=STEPS)
    return pol, env, layouts, jax.device_get(ep)


def _one_world_in_a_python_loop(pol, env, layouts, i, steps=STEPS):
    """World i of a rollout with PRNGKey(7), stepped one control step at a time by Policy.act."""
    key = jax.random.split(jax.random.PRNGKey(7), N)[i]
    lay = jax.tree_util.tree_map(lambda x: x[i], layouts)
    state = jax.jit(env.reset)(key, lay)
    observe = jax.jit(lambda s: env.observe_as_trained(s, pol.core.input_image_shape, pol.cameras))
    step = jax.jit(env.step)
    pol.reset()
    for _ in range(steps):
        state = step(state, pol.act(jax.device_get(observe(state))))
    return state


def test_one_world_in_a_python_loop_equals_the_batched_rollout(setup):
    """World i resets with split(rng, N)[i], then obs -> policy -> env.step each control step;
    Policy.act schedules queries with its own lax.cond (the one-level schedule), the rollout
    with its scan over queries around a scan over K steps (the two-level one)."""
    pol, env, layouts, ep = setup
    i = 2
    state = _one_world_in_a_python_loop(pol, env, layouts, i)
    np.testing.assert_allclose(np.asarray(state.data.qpos), ep.final_qpos[i], atol=1e-4)
    assert int(jnp.where(state.diverged, 0, state.score.stage)) == int(ep.score[i])
    np.testing.assert_array_equal(pol.clamp_counts, ep.clamps[i])
    assert ep.queries[i] == -(-STEPS // 4)  # chunk:4 -> a query every 4 steps
    assert np.all(ep.steps == STEPS)  # nobody succeeds in 12 steps: the cut-off ends them


def test_a_timeout_inside_a_query_block_stops_every_world_there(setup):
    """10 control steps at chunk:4: the third block's last two steps lie past the timeout. The
    rollout runs them without a guard (every world has ended at t + 1 == steps and is frozen),
    so each world must end exactly as 10 steps of the one-world loop do."""
    pol, env, layouts, _ = setup
    steps, i = 10, 1
    ep = jax.device_get(rollout.run(pol, env, layouts, jax.random.PRNGKey(7), steps=steps))
    assert np.all(ep.steps == steps) and np.all(ep.queries == 3)
    state = _one_world_in_a_python_loop(pol, env, layouts, i, steps)
    np.testing.assert_allclose(np.asarray(state.data.qpos), ep.final_qpos[i], atol=1e-4)
    np.testing.assert_array_equal(pol.clamp_counts, ep.clamps[i])


def test_an_abs_checkpoint_runs_in_the_eps_checkpoints_compiled_rollout(setup, tiny_checkpoint):
    """The encoding travels in the policy's params (flags), not its static core: a checkpoint of
    another encoding and the same configuration reuses the compiled rollout (the study's three
    encodings compile once), and acts as abs there: its batched world equals its own one-world
    loop, and differs from the eps policy's."""
    pol, env, layouts, ep = setup
    abs_pol = policy_lib.load(tiny_checkpoint("abs"), exec=EXEC)
    assert abs_pol.encoding == "abs" and abs_pol.core == pol.core
    builds = rollout._build.cache_info().misses
    got = jax.device_get(rollout.run(abs_pol, env, layouts, jax.random.PRNGKey(7), steps=STEPS))
    assert rollout._build.cache_info().misses == builds  # the same program, not a new build
    i = 1
    state = _one_world_in_a_python_loop(abs_pol, env, layouts, i)
    np.testing.assert_allclose(np.asarray(state.data.qpos), got.final_qpos[i], atol=1e-4)
    assert not np.allclose(got.final_qpos, ep.final_qpos, atol=1e-4)


def test_precompile_builds_the_program_run_runs(setup):
    """rollout.precompile (a benchmark's warm phase) compiles without running; what it returns
    is run's program: the same episodes, bit for bit, for the same reset key."""
    pol, env, layouts, ep = setup
    run_compiled = rollout.precompile(pol, env, layouts, steps=STEPS)
    again = jax.device_get(run_compiled(jax.random.PRNGKey(7)))
    np.testing.assert_array_equal(again.final_qpos, ep.final_qpos)
    np.testing.assert_array_equal(again.score, ep.score)
    np.testing.assert_array_equal(again.clamps, ep.clamps)


def test_evaluate_compile_only_compiles_the_program_evaluate_runs_and_writes_nothing(
        setup, tmp_path, capsys):
    """`jaxact.evaluate --compile-only` (the study compiles its evaluations beside training):
    nothing is written, and its program is the one rollout.run compiled for the same policy,
    world count and steps in `setup`: JAX serves it from that compilation (no XLA compile of
    a rollout happens), while the programs new to this process (the 7-layout draw) compile."""
    pol, *_ = setup
    compiled = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **kw: compiled.append(kw.get("fun_name", ""))
        if event == "/jax/core/compile/backend_compile_duration" else None)
    out = tmp_path / "never"
    args = ["--checkpoint", pol.source, "--episodes", str(N + 3), "--batch", str(N), "--steps",
            str(STEPS), "--exec", EXEC, "--split", "id", "--no-expert", "--no-progress",
            "--out", str(out), "--compile-only"]
    assert evaluate.main(args) == 0
    assert not out.exists()
    text = capsys.readouterr().out
    assert f"compiled the rollout ({N} worlds)" in text and text.count("compiling") == 1
    assert compiled and not [n for n in compiled if "rollout" in n], compiled


def test_a_diverged_world_leaves_the_others_bit_identical(setup):
    """... and the rollout that also keeps whole states (DAgger's branch points) is the same
    rollout: its snapshots are the states a Python loop reaches after that many steps."""
    pol, env, layouts, ep = setup
    bad = layouts._replace(bottle_pos=layouts.bottle_pos.at[1].set(jnp.nan))
    def with_snapshots(lay):
        return jax.device_get(rollout.run_with_snapshots(pol, env, lay, jax.random.PRNGKey(7),
                                                         at=(5, STEPS), steps=STEPS))

    (ep_good, _), (ep2, snaps) = with_snapshots(layouts), with_snapshots(bad)
    assert ep2.diverged[1] and ep2.score[1] == 0
    others = [0, 2, 3]
    np.testing.assert_array_equal(ep2.final_qpos[others], ep_good.final_qpos[others])
    np.testing.assert_array_equal(ep2.score[others], ep_good.score[others])
    # Another compiled program than rollout.run's (its carry holds the snapshots): the same
    # episodes up to float rounding, which contacts amplify (1.5e-4 measured after 12 steps).
    np.testing.assert_allclose(ep_good.final_qpos, ep.final_qpos, atol=1e-3)
    np.testing.assert_array_equal(ep_good.score, ep.score)
    np.testing.assert_array_equal(snaps.data.qpos[1], ep2.final_qpos)  # after the last step
    np.testing.assert_array_equal(snaps.t[0][others], [5] * 3)  # world 1 froze at its divergence
    i = 2
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(7), N)[i],
                               jax.tree_util.tree_map(lambda x: x[i], layouts))
    observe = jax.jit(lambda s: env.observe_as_trained(s, pol.core.input_image_shape, pol.cameras))
    step = jax.jit(env.step)
    pol.reset()
    for _ in range(5):
        state = step(state, pol.act(jax.device_get(observe(state))))
    np.testing.assert_allclose(snaps.data.qpos[0, i], np.asarray(state.data.qpos), atol=1e-4)
    np.testing.assert_allclose(snaps.data.qvel[0, i], np.asarray(state.data.qvel), atol=1e-3)
    with pytest.raises(ValueError, match="snapshot steps"):
        rollout.run_with_snapshots(pol, env, layouts, jax.random.PRNGKey(7), at=(0,), steps=STEPS)


def test_record_arguments_are_checked(setup):
    pol, env, layouts, _ = setup
    with pytest.raises(ValueError, match="record indices \\[9\\] out of range"):
        rollout.run(pol, env, layouts, jax.random.PRNGKey(0), steps=STEPS, record=(9,))
    with pytest.raises(ValueError, match="latency_steps 8 must be < the chunk length 8"):
        rollout.run(pol, env, layouts, jax.random.PRNGKey(0), steps=STEPS, latency_steps=8)


def test_recording_above_the_cpu_world_cap_is_refused(setup, monkeypatch):
    """Above sims.CPU_MAX_WORLDS the CPU rollout goes in slices of worlds (sims.in_world_slices,
    tested in test_sims_env); recorded trajectories do not have the world axis first, so
    recording there is refused by name rather than sliced wrongly."""
    import sims

    pol, env, layouts, _ = setup
    monkeypatch.setattr(sims, "CPU_MAX_WORLDS", 2)
    with pytest.raises(ValueError, match="recording worlds \\[1\\] of a 4-world rollout on the CPU"):
        rollout.run(pol, env, layouts, jax.random.PRNGKey(0), steps=STEPS, record=(1,))


def test_cluster_bootstrap_and_mcnemar_against_independent_formulas():
    rng = np.random.default_rng(0)
    x = rng.binomial(1, 0.3, 400).astype(float)
    e = intervals.cluster_bootstrap(x, resamples=4000)
    se = np.sqrt(x.mean() * (1 - x.mean()) / len(x))  # the normal approximation
    assert abs((e.hi - e.lo) / 2 - 1.96 * se) < 0.15 * 1.96 * se
    # clusters of identical repeats carry one layout's information, not four
    xc = np.repeat(x[:100], 4)
    wide = intervals.cluster_bootstrap(xc, clusters=np.repeat(np.arange(100), 4))
    narrow = intervals.cluster_bootstrap(xc)
    assert (wide.hi - wide.lo) > 1.6 * (narrow.hi - narrow.lo)
    m = intervals.mcnemar([1, 1, 1, 1, 1, 0, 0], [0, 0, 0, 0, 0, 0, 1])
    assert (m["a_only"], m["b_only"]) == (5, 1)
    assert abs(m["p_value"] - 2 * (1 + 6) / 2 ** 6) < 1e-12  # exact two-sided binomial


def test_summarize_counts_the_rails_and_arm_clamps_apart_from_the_grippers():
    """An episode whose only clamps are the gripper's is clamped but has no rail or arm clamp;
    the per-joint counts are episodes, not clamp events."""
    from sims.facts import JOINTS
    from jaxact.spec import GHOST

    clamps = np.zeros((4, 10), np.int32)
    clamps[0, 9] = 190  # the gripper alone, many times
    clamps[1, [0, 9]] = (2, 5)  # the X rail and the gripper
    clamps[2, 4] = 1  # one arm joint once
    res = {"score": np.array([1, 0, 4, 4]), "success": np.array([False, False, True, True]),
           "stage_step": np.full((4, 4), -1), "diverged": np.zeros(4, bool),
           "clamps": clamps, "clamp_steps": (clamps > 0).sum(1) * 3,
           "contact_steps": np.zeros(4, np.int32), "upper_board_steps": np.zeros(4, np.int32),
           "upright_at_end": np.zeros(4, bool)}
    s = evaluate.summarize(res, 0.02, 0, GHOST.joint_names, JOINTS.rails_and_arm)
    assert s["clamp_episodes"]["value"] == 0.75
    assert s["arm_clamp_episodes"]["value"] == 0.5  # episodes 1 and 2
    assert s["failures"]["with_clamps"] == 2 and s["failures"]["with_arm_clamps"] == 1
    by = s["clamp_episodes_by_joint"]
    assert (by["gripper"], by["rail_x"], by["arm_3"], by["rail_z"]) == (2, 1, 1, 0)
    assert "(1 of the rails or arm)" in evaluate.format_details("p", {"id": s}, ["id"])
    with pytest.raises(ValueError, match="9 joints, the spec names 10"):
        evaluate.summarize({**res, "clamps": clamps[:, :9]}, 0.02, 0, GHOST.joint_names,
                           JOINTS.rails_and_arm)


def test_evaluate_videos_replay_the_best_and_worst_episodes(setup, tmp_path):
    """--videos 1: the best and the worst episode as mp4s that decode to one frame per two
    control steps of the episode, the overview (256 px) beside the policy's cameras."""
    import imageio.v2 as imageio

    pol, *_ = setup
    out = tmp_path / "eval"
    assert evaluate.main(["--checkpoint", pol.source, "--episodes", str(N), "--batch", str(N),
                          "--steps", str(STEPS), "--exec", EXEC, "--split", "id", "--no-expert",
                          "--no-progress", "--videos", "1", "--video-size", "16",
                          "--out", str(out)]) == 0
    files = sorted((out / "videos").iterdir())
    assert [f.name.split("_")[0] for f in files] == ["best0", "worst0"], files
    scores = []
    for f in files:
        frames = imageio.mimread(f)
        assert frames[0].shape == (256, 256 + 16, 3), frames[0].shape
        assert 1 <= len(frames) <= (STEPS + 1) // 2
        scores.append(int(f.stem.rsplit("score", 1)[1]))
    assert 4 >= scores[0] >= scores[1] >= 0  # best, then worst


def test_evaluate_sweep_runs_every_offset_and_the_study_keeps_it_per_episode(setup, tmp_path):
    """--sweep 1: one ID scene at each (dx, dz) of the grid, in the grid's order; eval.json
    names each episode's offset, and the study's stage row (paper_study._sweep_row) keeps
    them with the scene index."""
    import sys
    from pathlib import Path

    from sims import layouts as sim_layouts

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import paper_study

    pol, *_ = setup
    out = tmp_path / "sweep"
    assert evaluate.main(["--checkpoint", pol.source, "--split", "id", "--episodes", str(N),
                          "--batch", str(N), "--steps", str(STEPS), "--exec", EXEC, "--no-expert",
                          "--no-progress", "--sweep", "1", "--out", str(out)]) == 0
    doc = json.loads((out / "eval.json").read_text())
    grid = [[dx, dz] for dx in sim_layouts.SWEEP_DX for dz in sim_layouts.SWEEP_DZ]
    np.testing.assert_allclose(doc["sweep_dxdz"], grid, atol=1e-6)
    (label, cells), = doc["sweep"].items()
    assert len(cells) == len(grid) and (out / "sweep.png").stat().st_size > 1000
    row = paper_study._sweep_row(doc)
    assert len(row["success"]) == len(grid) and set(row["scene"]) == {0}
    assert row["score"] == doc["episodes"][label]["sweep"]["score"]


def test_evaluate_cli_end_to_end(setup, tmp_path, capsys):
    pol, *_ = setup
    out = tmp_path / "eval"
    args = ["--checkpoint", pol.source, "--episodes", str(N), "--batch", str(N), "--steps",
            str(STEPS), "--exec", EXEC, "--no-expert", "--no-progress", "--out", str(out)]
    assert evaluate.main(args) == 0
    text = capsys.readouterr().out
    assert "Table I" in text and "Table II" in text and "(n=4)" in text
    doc = json.loads((out / "eval.json").read_text())
    assert doc["manifest"]["schema_version"] == evaluate.EVAL_SCHEMA
    assert doc["manifest"]["policies"][0]["exec"] == EXEC
    assert len(doc["manifest"]["reset_keys"]["id"]) == N
    assert (out / "heatmap.png").stat().st_size > 1000
    label = next(iter(doc["summaries"]))
    assert doc["summaries"][label]["id"]["episodes"] == N
    assert doc["summaries"][label]["total"]["episodes"] == 2 * N
    # resumable: a rerun reuses the finished batches
    parts = sorted(p.name for p in (out / "parts").glob("*.npz"))
    assert parts == [f"p0_id_000000-{N:06d}.npz", f"p0_ood_000000-{N:06d}.npz"]
    mtimes = [(out / "parts" / p).stat().st_mtime_ns for p in parts]
    assert evaluate.main(args) == 0
    assert [(out / "parts" / p).stat().st_mtime_ns for p in parts] == mtimes
    # ... also with another batch size (a GPU's finished batches summarized on a CPU)
    summary = doc["summaries"][label]
    again = [*args[:args.index("--batch")], "--batch", "2", *args[args.index("--batch") + 2:]]
    assert evaluate.main(again) == 0
    assert [(out / "parts" / p).stat().st_mtime_ns for p in parts] == mtimes
    assert json.loads((out / "eval.json").read_text())["summaries"][label] == summary
    # --compare with a copy of the run (the same directory name, the same weights; same layouts
    # and keys): two rows, the paired difference exactly 0 and no discordant pair (CPU rollouts
    # are deterministic)
    import shutil
    from pathlib import Path

    twin = tmp_path / "twin" / Path(pol.source).name
    shutil.copytree(pol.source, twin, ignore=shutil.ignore_patterns("eval"))
    cmp_out = tmp_path / "cmp"
    assert evaluate.main([*args[:-1], str(cmp_out), "--compare", str(twin)]) == 0
    doc = json.loads((cmp_out / "eval.json").read_text())
    rows = [k for k in doc["summaries"]]
    assert len(rows) == 2 and rows[0] != rows[1]
    (other, by_split), = doc["comparison"].items()
    for split in ("id", "ood"):
        d = by_split[split]["score_difference"]
        assert d["value"] == d["lo"] == d["hi"] == 0.0
        assert by_split[split]["success_mcnemar"]["a_only"] == 0
        assert by_split[split]["success_mcnemar"]["b_only"] == 0
    assert (cmp_out / "compare.png").stat().st_size > 1000
    # CLI mistakes: one line on stderr, exit 2
    capsys.readouterr()
    assert evaluate.main(["--checkpoint", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such run" in err[0]
    assert evaluate.main(["--checkpoint", pol.source, "--exec", "sometimes"]) == 2
    assert evaluate.main(["--checkpoint", pol.source, "--episodes", "0"]) == 2


def test_finished_batches_are_reused_whatever_the_batch_size(tmp_path):
    """Parts name the episodes they hold: a rerun with another batch size rolls only the
    episodes no part has, and the result equals one pass over all of them."""
    n = 10
    layouts = np.arange(n, dtype=np.float32)
    keys = np.arange(n)
    calls = []

    def fn(lay, k):  # padded to the batch: the result depends on the episode only
        calls.append(len(lay))
        return {"score": np.asarray(lay) * 2 + 1, "key": np.asarray(k)}

    parts = tmp_path / "parts"
    parts.mkdir()
    run = lambda batch: evaluate._run_batches("p0_id", fn, layouts, keys, batch, parts, "t",
                                              False, lambda *_: None)
    first = run(4)
    assert sorted(p.name for p in parts.iterdir()) == [
        "p0_id_000000-000004.npz", "p0_id_000004-000008.npz", "p0_id_000008-000010.npz"]
    (parts / "p0_id_000004-000008.npz").unlink()  # as if cut there
    calls.clear()
    second = run(3)  # 4..7 again, in batches of 3 that stop where the next saved part starts
    assert calls == [3, 3]
    assert sorted(p.name for p in parts.iterdir()) == [
        "p0_id_000000-000004.npz", "p0_id_000004-000007.npz", "p0_id_000007-000008.npz",
        "p0_id_000008-000010.npz"]
    for out in (first, second):
        np.testing.assert_array_equal(out["score"], layouts * 2 + 1)
        np.testing.assert_array_equal(out["key"], keys)
    # what decides whether parts/ is kept: not the batch, the reference rows or the videos
    # (a GPU run cut during the expert's row, resumed with --no-expert), but the layouts' seed
    base = evaluate.EvalConfig(checkpoint="run", seed=0).to_dict()
    key = evaluate.rollout_key
    assert key({**base, "batch": 7, "expert": False, "videos": 2}) == key(base)
    assert key({**base, "seed": 1}) != key(base)


@pytest.fixture(scope="module")
def expert_demo():
    """One successful expert episode, its layout and its reset key."""
    from sims import collect

    # The same shapes as tests/test_collect.py: its compiled expert rollout is reused.
    kept, _ = collect.collect_episodes(1, ("A", "B"), seed=5, batch=4, image_size=0, progress=False)
    ep = kept[0]
    assert ep["meta"]["score"] == 4
    layout = collect.layout_from_arrays(ep["sim_episode"])
    key = collect.episode_keys_for(5, ep["meta"]["episode_key"], 1)[0]
    return ep, layout, collect.episode_keys(key)[0]


def test_expert_actions_replayed_through_encode_decode_score_as_the_expert(expert_demo, tmp_path):
    """The chain's round trip in closed loop: the expert's recorded actions, encoded and
    normalized as training targets and then unnormalized and decoded against the *live* state
    (as a policy's output is), drive the robot to the expert's score in every encoding."""
    import sims
    from sims import collect

    import jaxact.datasets as jd
    from jaxact import encodings
    from jaxact.spec import GHOST

    ep, layout, k_reset = expert_demo
    jd.write_dataset(tmp_path / "one", [ep], GHOST, source=collect.SOURCE)
    ds = jd.open_dataset(tmp_path / "one")
    env = sims.make("bottle_recovery", image_size=None)
    h = 8
    actions = np.asarray(ep["action"], np.float32)
    padded = jnp.asarray(np.concatenate([actions, np.repeat(actions[-1:], h, 0)]))
    chains = [jd.BatchPipeline(ds, encoding=e, chunk=h, batch_size=2, threads=0).chain
              for e in encodings.names()]

    def round_trip(chain):
        def f(chunk, s, s0):
            return chain.decode_actions(chain.model_targets(chunk, s, s0, jnp), s, s0, jnp)[0]
        return f

    @jax.jit
    def replay(which):
        state = env.reset(k_reset, layout)
        s0 = env.joint_state(state)

        def body(state, t):
            chunk = jax.lax.dynamic_slice_in_dim(padded, t, h)
            s = env.joint_state(state)
            a = jax.lax.switch(which, [round_trip(c) for c in chains], chunk, s, s0)
            return env.step(state, a), jnp.abs(a - chunk[0]).max()

        state, err = jax.lax.scan(body, state, jnp.arange(len(actions)))
        return env.episode_score(state), err.max()

    for i, name in enumerate(encodings.names()):
        score, err = replay(i)
        assert int(score) == 4, name
        assert float(err) < 1e-5, (name, float(err))  # the round trip moves targets by ulps


def test_open_loop_references_replay_a_demo_and_hold_the_floor(expert_demo):
    """The study's reference rows: the demonstration replayed open-loop from its own layout
    and reset scores as the expert did (the episode-wise shift is zero there); shifted to a
    start 4 cm further along the rail, the same plan moves the rails by the same 4 cm; a
    holding world scores 0 and ends where it started (one compilation for all three)."""
    import sims

    ep, layout, k_reset = expert_demo
    env = sims.make("bottle_recovery", image_size=None)
    shifted = layout._replace(rail_start=layout.rail_start + jnp.asarray([0.04, 0.0]))
    lay = jax.tree_util.tree_map(lambda *x: jnp.stack(x), layout, shifted, layout)
    keys = jnp.stack([k_reset] * 3)
    actions = np.asarray(ep["action"], np.float32)
    plan = np.stack([actions] * 3)
    s0 = np.stack([np.asarray(ep["state"][0], np.float32)] * 3)
    out = jax.device_get(rollout.open_loop(env, lay, keys, plan, s0, hold=[False, False, True],
                                           steps=len(actions) + 50, contacts=False))
    assert out.score[0] == ep["meta"]["score"] == 4 and out.success[0]
    assert out.steps[0] <= len(actions)  # ended at its stage 4, like the recorded episode
    assert out.score[2] == 0 and not out.success[2]
    reset_state = jax.jit(env.reset)(k_reset, layout)
    q0 = np.asarray(env.joint_state(reset_state))
    q_end = out.final_qpos[2][np.asarray(env.qpos_ids)]
    np.testing.assert_allclose(q_end[2:9], q0[2:9], atol=2e-3)  # held: the arm stays put
    # the shifted world's rail follows the plan's targets, 4 cm further along
    rail_x = int(env.qpos_ids[0])
    t_end = int(out.steps[1])
    target = actions[min(t_end, len(actions)) - 1, 0] + 0.04
    assert abs(out.final_qpos[1][rail_x] - target) < 0.01


def test_split_train_starts_each_world_as_its_demonstration_did(expert_demo, tmp_path):
    """--split train's worlds: a sims.collect episode's own layout and reset key (the reset
    reproduces its recorded first state); an episode jaxact.feedback added keeps its layout but
    gets fresh start noise (its keys are drawn another way); a branch episode is left out."""
    import types

    import sims
    from sims import collect

    import jaxact.datasets as jd
    from jaxact.spec import GHOST

    ep, layout, k_reset = expert_demo
    fed = {**ep, "meta": {**ep["meta"], "feedback": {"round": 1}}}
    branch = {**ep, "origin": {"state": np.asarray(ep["state"][0]), "ft": np.zeros(6, np.float32)}}
    jd.write_dataset(tmp_path / "ds", [ep, fed, branch], GHOST, source=collect.SOURCE)
    meta = {"config": {"dataset": str(tmp_path / "ds")}, "data": {"episodes": [2, 1, 0]}}
    logged = []
    lay, keys = evaluate.training_layouts(types.SimpleNamespace(meta=meta), 5, logged.append)
    assert keys.shape == (2, 2) and evaluate._count(lay) == 2  # episodes 1 and 0, in that order
    for f in lay._fields:
        np.testing.assert_array_equal(np.asarray(getattr(lay, f))[1], np.asarray(getattr(layout, f)))
        np.testing.assert_array_equal(np.asarray(getattr(lay, f))[0], np.asarray(getattr(layout, f)))
    np.testing.assert_array_equal(np.asarray(keys[1]), np.asarray(k_reset))
    assert not np.array_equal(np.asarray(keys[0]), np.asarray(k_reset))
    env = sims.make("bottle_recovery", image_size=None)
    first = np.asarray(env.joint_state(jax.jit(env.reset)(keys[1], layout)))
    np.testing.assert_allclose(first, np.asarray(ep["state"][0]), atol=1e-6)
    assert any("1 branch episodes" in m for m in logged)
    assert any("1 without a recorded reset key" in m for m in logged)
    one, _ = evaluate.training_layouts(types.SimpleNamespace(meta=meta), 1, logged.append)
    assert evaluate._count(one) == 1
