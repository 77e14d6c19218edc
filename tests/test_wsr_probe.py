"""wsr_probe.py: curves and feasible on a tiny real run, WSR and overlap on hand-made
checkpoints, the Gaussian demo against its closed form, and bad input."""

import csv
import dataclasses
import json
import math
import os

import jax
import numpy as np
import pytest
from flax import serialization
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import plad_dqn_jax as dqn
import plad_sac_jax as sac
from plad_utils.checkpoints import read_checkpoint
from plad_utils.mujoco_envs import EvalEnvs, episode_returns
import wsr_probe


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    args = dataclasses.replace(sac.Args(), env_id="Hopper-v4", prune_method="dense", total_timesteps=900,
                               learning_starts=200, batch_size=16, hidden_dim=16, checkpoint_freq=300, eval_freq=0,
                               track_wsr_freq=300, log_freq=300, progress_freq=900, runs_dir=str(tmp_path_factory.mktemp("runs")))
    return sac.main(args)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_curves_writes_csv_plots_and_scalars(tiny_run):
    wsr_probe.curves([tiny_run])
    rows = read_csv(os.path.join(tiny_run, "curves.csv"))
    assert list(rows[0]) == ["step", "network", "layer", "metric", "value"]
    assert {r["step"] for r in rows} == {"600", "900"}  # k = one checkpoint spacing
    assert {r["metric"] for r in rows} == {"wsr", "wsr_sum", "wsr_mean", "overlap", "grad_shrinkage", "grad_shrinkage_mean"}
    assert {(r["network"], r["metric"]) for r in rows if r["metric"] == "grad_shrinkage"} == {
        ("actor", "grad_shrinkage"), ("critic", "grad_shrinkage")}
    for name in ("wsr.png", "overlap.png", "grad_shrinkage.png"):
        assert os.path.getsize(os.path.join(tiny_run, name)) > 0
    ea = EventAccumulator(os.path.join(tiny_run, "probe"))
    ea.Reload()
    assert {"probe/wsr_actor", "probe/wsr_critic", "probe/overlap_actor", "probe/wsr_actor/fc1/kernel"} <= set(ea.Tags()["scalars"])
    # the probe's model WSR is the training script's online plasticity/wsr_actor at the same step
    online = EventAccumulator(tiny_run)
    online.Reload()
    online_wsr = {e.step: e.value for e in online.Scalars("plasticity/wsr_actor")}
    probe_wsr = {int(r["step"]): float(r["value"]) for r in rows if r["network"] == "actor" and r["metric"] == "wsr_sum"}
    for step, value in probe_wsr.items():
        assert value == pytest.approx(online_wsr[step], abs=1e-5)


@pytest.mark.slow
def test_sac_gradient_shrinkage_compares_each_checkpoints_gradients_on_one_batch_and_key(tiny_run, tmp_path):
    """Figs. 15-17: the SAC gradients of the gradient shrinkage ratio change only with the weights. A checkpoint
    that repeats the one before (step 600's file replaced by step 300's) has the same gradients, so nothing
    shrinks (exactly 0); a batch or a sampling key drawn anew per checkpoint would make about half shrink.
    Against a real later checkpoint some do (gradients all taken at the newest weights would give 0 there too)."""
    import shutil

    run = str(tmp_path / "run")
    shutil.copytree(tiny_run, run)
    shutil.copy(os.path.join(run, "checkpoints", "step_00000300.msgpack"), os.path.join(run, "checkpoints", "step_00000600.msgpack"))
    rows = wsr_probe.run_curves(run, k=1)
    shrink = {(r["network"], i): r["value"] for i, r in enumerate(r for r in rows if r["metric"] == "grad_shrinkage_mean")}
    by_net = {net: [v for (n, _), v in sorted(shrink.items(), key=lambda kv: kv[0][1]) if n == net] for net in ("actor", "critic")}
    for net, (repeat, later) in by_net.items():
        assert repeat == 0.0, net  # the copy of step 300 against step 300
        assert 0.05 < later < 0.95, net  # step 900 against the copy


@pytest.mark.slow
def test_plasticity_over_checkpoints_matches_the_online_values_that_need_no_batch(tiny_run):
    """The offline metrics come from each checkpoint's own state: its parameter norm and grown fraction
    (which need no batch) equal the online plasticity/ scalars at the same steps (log and WSR every
    300 steps, like the checkpoints); a checkpoint read out of order or the wrong state would differ."""
    wsr_probe.plasticity([tiny_run])
    rows = read_csv(os.path.join(tiny_run, "plasticity.csv"))
    assert {r["metric"] for r in rows} == {"dormant_tau0.025", "dormant_tau0", "srank", "effective_rank", "feature_norm",
                                           "param_norm", "grad_norm", "grown"}
    online = EventAccumulator(tiny_run, size_guidance={"scalars": 0})
    online.Reload()
    for metric, steps in (("param_norm", {300, 600, 900}), ("grown", {600, 900})):
        for net in ("actor", "critic"):
            offline = {int(r["step"]): float(r["value"]) for r in rows
                       if r["metric"] == metric and r["network"] == net and r["layer"] == "model"}
            logged = {e.step: e.value for e in online.Scalars(f"plasticity/{metric}_{net}")}
            assert set(offline) == steps
            for step in steps:
                assert offline[step] == pytest.approx(logged[step], rel=1e-5), (metric, net, step)
    assert os.path.getsize(os.path.join(tiny_run, "plasticity.png")) > 0
    ea = EventAccumulator(os.path.join(tiny_run, "probe"))
    ea.Reload()
    assert {"probe/srank_actor", "probe/dormant_tau0.025_critic/fc1"} <= set(ea.Tags()["scalars"])


@pytest.mark.slow
def test_feasible_writes_csv_and_plot(tiny_run):
    wsr_probe.feasible(tiny_run, ratios=(0.5, 0.9), eval_episodes=1, checkpoints=[300, 900])
    rows = read_csv(os.path.join(tiny_run, "feasible.csv"))
    assert list(rows[0]) == ["step", "ratio", "mean_return", "feasible_ratio"]
    assert [(r["step"], r["ratio"]) for r in rows] == [("300", "0.0"), ("300", "0.5"), ("300", "0.9"),
                                                        ("900", "0.0"), ("900", "0.5"), ("900", "0.9")]
    assert os.path.getsize(os.path.join(tiny_run, "feasible.png")) > 0


@pytest.mark.slow
def test_a_damaged_checkpoint_or_a_run_given_twice_is_refused_before_any_work(tiny_run, tmp_path, monkeypatch):
    """Before: feasible and plasticity evaluated the checkpoints before a truncated one and then stopped on
    it (feasible's error on the end of its progress line); curves took a run given twice as two seeds."""
    import shutil
    run = str(tmp_path / "copy")
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("*.png", "*.csv", "probe"))
    with open(os.path.join(run, "checkpoints", "step_00000600.msgpack"), "r+b") as f:
        f.truncate(100)

    def work(*args):
        raise AssertionError("a checkpoint was evaluated before every checkpoint was found readable")
    monkeypatch.setattr(wsr_probe, "evaluate_ratios", work)
    monkeypatch.setattr(wsr_probe, "run_plasticity", work)
    for probe in (lambda: wsr_probe.feasible(run, ratios=(0.5,), eval_episodes=1),
                  lambda: wsr_probe.plasticity([run], batch_size=8)):
        with pytest.raises(SystemExit, match="step_00000600.msgpack cannot be read"):
            probe()
    with pytest.raises(SystemExit, match="given more than once: " + tiny_run):
        wsr_probe.curves([tiny_run, tiny_run + "/"], out=str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()


def test_feasible_ratio_is_the_largest_that_keeps_the_return():
    assert wsr_probe.feasible_ratio([0.0, 0.5, 0.8, 0.9], np.array([100.0, 99.0, 96.0, 50.0]), 0.95) == 0.8
    assert wsr_probe.feasible_ratio([0.0, 0.5], np.array([-100.0, -104.0]), 0.95) == 0.5  # within 5% of |return|


def test_prune_one_shot_reaches_the_ratio_by_magnitude():
    w = np.arange(1.0, 21.0).reshape(4, 5)
    pruned = wsr_probe.prune_one_shot({"k": w, "b": np.ones(5)}, 0.75)
    np.testing.assert_array_equal(np.asarray(pruned["k"]) != 0, w > 15)
    np.testing.assert_array_equal(pruned["b"], np.ones(5))


def write_checkpoint(run_dir, step, actor_kernel, critic_kernel, version=sac.SCRIPT.checkpoint_format, env_id="Hopper-v4",
                     **flags):
    """A hand-made checkpoint of a dense run: one kernel per network."""
    actor = {"params": {"fc1": {"kernel": actor_kernel, "bias": np.zeros(actor_kernel.shape[1])}}}
    critic = {"qf1": {"params": {"fc1": {"kernel": critic_kernel, "bias": np.zeros(1)}}},
              "qf2": {"params": {"fc1": {"kernel": critic_kernel, "bias": np.zeros(1)}}}}
    none = lambda t: jax.tree_util.tree_map(lambda _: None, t)  # noqa: E731
    payload = {"format_version": version, "algorithm": "sac", "step": step,
               "args": json.dumps(dataclasses.asdict(sac.Args(prune_method="dense", env_id=env_id, **flags))),
               "state": {"actor_params": actor, "critic_params": critic}, "masks": {"actor": none(actor), "critic": none(critic)}}
    os.makedirs(os.path.join(run_dir, "checkpoints"), exist_ok=True)
    with open(os.path.join(run_dir, "checkpoints", f"step_{step:08d}.msgpack"), "wb") as f:
        f.write(serialization.msgpack_serialize(payload))


def test_wsr_and_overlap_on_hand_made_checkpoints_equal_the_hand_count(tmp_path):
    run = str(tmp_path / "run")
    a0 = np.array([[1.0, 1.0, 1.0, 1.0]])
    a1 = np.array([[0.5, 2.0, 0.5, 2.0]])  # shrank: positions 0, 2
    a2 = np.array([[0.1, 3.0, 0.4, 1.0]])  # shrank: 0, 2, 3
    c = np.array([[1.0], [2.0]])
    for step, a, ck in ((100, a0, c), (200, a1, c * 0.5), (300, a2, c * 0.25)):
        write_checkpoint(run, step, a, ck)
    rows = wsr_probe.run_curves(run, k=1)
    get = lambda step, net, metric: [r["value"] for r in rows  # noqa: E731
                                     if (r["step"], r["network"], r["metric"]) == (step, net, metric)]
    assert get(200, "actor", "wsr") == [0.5] and get(300, "actor", "wsr") == [0.75]
    assert get(200, "critic", "wsr_sum") == [1.0]  # each twin: both weights shrank; averaged over twins
    # shrinking sets {0, 2} at 200 and {0, 2, 3} at 300 (final): overlap = 2 / min(2, 3)
    assert get(200, "actor", "overlap") == [1.0]
    a1_alt = np.array([[2.0, 0.5, 0.5, 2.0]])  # shrinking set {1, 2}: overlap with {0, 2, 3} = 1/2
    write_checkpoint(run, 200, a1_alt, c * 0.5)
    assert [r["value"] for r in wsr_probe.run_curves(run, 1)
            if (r["step"], r["network"], r["metric"]) == (200, "actor", "overlap")] == [0.5]


def test_curves_refuses_runs_of_different_configurations_as_seeds_of_one(tmp_path):
    """Given a SAC run and a DQN run (or two envs), curves plotted them together as seeds."""
    for name, env in (("a", "Hopper-v4"), ("b", "Hopper-v4"), ("c", "Ant-v4")):
        for step in (100, 200):
            write_checkpoint(str(tmp_path / name), step, np.ones((1, 2)) * step, np.ones((2, 1)), env_id=env)
    with pytest.raises(SystemExit, match="must be seeds of one configuration.*Ant-v4"):
        wsr_probe.curves([str(tmp_path / "a"), str(tmp_path / "c")], out=str(tmp_path / "out"))
    assert not (tmp_path / "out").exists() and not (tmp_path / "a" / "curves.csv").exists()
    wsr_probe.curves([str(tmp_path / "a"), str(tmp_path / "b")], out=str(tmp_path / "out"))
    assert (tmp_path / "out" / "wsr.png").exists()


def test_gaussian_demo_matches_the_closed_form():
    n = 20000
    for s_old, s_new, sampled, exact in wsr_probe.gaussian_demo((0.6, 0.8, 1.0), samples=n, seed=3):
        assert exact == pytest.approx(2 / math.pi * math.atan(s_old / s_new))
        assert abs(sampled - exact) < 4 * math.sqrt(0.25 / n)


def test_bad_runs_get_one_line_and_nothing_is_written(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        wsr_probe.curves([str(tmp_path / "missing")])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SystemExit, match="no checkpoints"):
        wsr_probe.curves([str(empty)])
    for subcommand in (wsr_probe.curves, wsr_probe.plasticity):
        with pytest.raises(SystemExit, match="give at least one run folder"):  # (was commonpath's traceback)
            subcommand([])
    for subcommand in (wsr_probe.curves, wsr_probe.plasticity):  # (was a traceback from numpy's generator)
        with pytest.raises(SystemExit, match=r"--seed must be in \[0, 4294967295\], got -1"):
            subcommand([str(empty)], seed=-1)
    with pytest.raises(SystemExit, match="--seed must be in"):
        wsr_probe.gaussian_demo(seed=-1)
    for flags, message in (({"ratios": ()}, "at least one ratio above 0"), ({"ratios": (0.0,)}, "at least one ratio above 0"),
                           ({"max_eval_steps": 0}, "--max-eval-steps must be a positive integer")):  # (both ran: nonsense)
        with pytest.raises(SystemExit, match=message):
            wsr_probe.feasible(str(empty), **flags)
    old = str(tmp_path / "old")
    for step in (100, 200):
        write_checkpoint(old, step, np.ones((1, 2)), np.ones((2, 1)), version=0)
    with pytest.raises(SystemExit, match="format 0"):
        wsr_probe.feasible(old)
    assert sorted(os.listdir(old)) == ["checkpoints"]
    assert os.listdir(empty) == []


def test_an_unwritable_output_is_one_line_before_any_work(tmp_path, monkeypatch):
    """--out where no folder can be made gave makedirs' traceback after the work (plasticity's: after every
    checkpoint was evaluated); too large a --k made the --out folder before refusing."""
    run = str(tmp_path / "run")
    for step in (100, 200):
        write_checkpoint(run, step, np.ones((1, 2)) * step, np.ones((2, 1)))
    (tmp_path / "file").write_text("")
    bad_out = str(tmp_path / "file" / "plots")  # (under a file: no folder can be made there, not even by root)

    def work(*args):
        raise AssertionError("work done before the outputs were checked")
    monkeypatch.setattr(wsr_probe, "run_plasticity", work)
    monkeypatch.setattr(wsr_probe, "run_curves", work)
    for probe in (lambda: wsr_probe.curves([run], out=bad_out), lambda: wsr_probe.plasticity([run], out=bad_out)):
        with pytest.raises(SystemExit, match=f"--out '{bad_out}' is not a writable folder"):
            probe()
    with pytest.raises(SystemExit, match="--k 2 needs at least 3"):
        wsr_probe.curves([run], k=2, out=str(tmp_path / "new"))
    assert not (tmp_path / "new").exists() and sorted(os.listdir(run)) == ["checkpoints"]


@pytest.mark.slow
def test_curves_and_feasible_read_dqn_checkpoints_with_gradient_shrinkage(tmp_path):
    args = dataclasses.replace(dqn.Args(), total_timesteps=600, learning_starts=100, buffer_size=1000, batch_size=8,
                               track_wsr_freq=200, probe_batch_size=16, checkpoint_freq=200, progress_freq=600,
                               runs_dir=str(tmp_path))
    run = dqn.main(args)
    wsr_probe.curves([run])
    rows = read_csv(os.path.join(run, "curves.csv"))
    assert {r["network"] for r in rows} == {"q_network"}
    grad = {int(r["step"]): float(r["value"]) for r in rows if r["metric"] == "grad_shrinkage_mean"}
    assert sorted(grad) == [400, 600]  # checkpoints 200, 400, 600 carry probe gradients
    # Eq. 2 on the probe gradients, computed here from the checkpoint files
    probe = {}
    for step in (200, 400, 600):
        g = read_checkpoint(os.path.join(run, "checkpoints", f"step_{step:08d}.msgpack"))["probe_gradients"]["params"]
        probe[step] = [g[layer]["kernel"] for layer in sorted(g)]
    for step, prev in ((400, 200), (600, 400)):
        expected = np.mean([np.mean(np.abs(a) < np.abs(b)) for a, b in zip(probe[step], probe[prev])])
        assert grad[step] == pytest.approx(expected, abs=1e-6)
    assert os.path.getsize(os.path.join(run, "grad_shrinkage.png")) > 0
    wsr_probe.plasticity([run])  # on the run's probe batch; conv channels are units
    rows = read_csv(os.path.join(run, "plasticity.csv"))
    assert {r["network"] for r in rows} == {"q_network"}
    assert {r["layer"] for r in rows if r["metric"] == "dormant_tau0"} == {"model", "conv1", "conv2", "conv3", "fc1"}
    assert sorted({int(r["step"]) for r in rows if r["metric"] == "grown"}) == [400, 600]
    wsr_probe.feasible(run, ratios=(0.9,), eval_episodes=1, checkpoints=[600], max_eval_steps=50)
    assert [r["ratio"] for r in read_csv(os.path.join(run, "feasible.csv"))] == ["0.0", "0.9"]


@pytest.mark.slow
def test_feasible_evaluates_the_policy_the_run_acts_with(tmp_path):
    """The unpruned policy of the feasible ratio is the one the run acts with: at a checkpoint of a PlaD run
    (LayerNorm DWR), its return equals the script's deterministic policy's on the same evaluation seeds.
    Before, the probe built the actor without its LayerNorms and scored another policy (25.2 against 19.9)."""
    args = dataclasses.replace(sac.Args(), env_id="Hopper-v4", total_timesteps=600, learning_starts=200, batch_size=16,
                               hidden_dim=16, prune_start=200, prune_end=500, prune_freq=100, memory_reset_interval=400,
                               collection_after_reset=16, checkpoint_freq=300, eval_freq=0, log_freq=300,
                               progress_freq=600, runs_dir=str(tmp_path))
    run = sac.main(args)
    ckpt = wsr_probe.load_checkpoint(os.path.join(run, "checkpoints", "step_00000600.msgpack"))
    assert sac.has_layer_norm(ckpt.args) and "ln1" in json.dumps(jax.tree_util.tree_map(np.shape, ckpt.networks["actor"]))
    returns = wsr_probe.evaluate_ratios(ckpt, [0.0], 3, 1000)
    envs = EvalEnvs(dataclasses.replace(ckpt.args, eval_episodes=3), str(tmp_path))
    space = envs.single_action_space
    agent = sac.make_sac(ckpt.args, envs.single_observation_space.shape[0], space.shape[0], (space.high - space.low) / 2.0,
                         (space.high + space.low) / 2.0)
    expected = episode_returns(envs, lambda o: sac.act_deterministic(agent, ckpt.networks["actor"], o),
                                   seed=ckpt.args.seed + 10_000)
    assert returns[0] == pytest.approx(expected.mean(), rel=1e-4)


def test_no_feasible_ratio_is_reported_for_a_policy_whose_return_is_0():
    """Every pruned policy "kept 95%" of a return of 0, so the largest ratio was reported as feasible."""
    assert math.isnan(wsr_probe.feasible_ratio([0.0, 0.5, 0.9], np.array([0.0, 0.0, -1.0]), 0.95))
    assert wsr_probe.feasible_ratio([0.0, 0.5, 0.9], np.array([100.0, 96.0, 10.0]), 0.95) == 0.5


def test_curves_refuses_seeds_of_other_settings_and_notes_a_gap(tmp_path, capsys):
    """Runs of other hidden sizes or lengths were averaged as seeds of one curve; a checkpoint deleted from the
    middle made one WSR span two intervals, silently."""
    for name, flags in (("a", {}), ("wide", {"hidden_dim": 512}), ("long", {"total_timesteps": 2_000_000})):
        for step in (100, 200, 300):
            write_checkpoint(str(tmp_path / name), step, np.ones((1, 2)) * step, np.ones((2, 1)), **flags)
    for other, flag in (("wide", "--hidden-dim"), ("long", "--total-timesteps")):
        with pytest.raises(SystemExit, match=f"they differ in {flag}"):
            wsr_probe.curves([str(tmp_path / "a"), str(tmp_path / other)], out=str(tmp_path / "out"))
    os.remove(tmp_path / "a" / "checkpoints" / "step_00000200.msgpack")
    write_checkpoint(str(tmp_path / "a"), 400, np.ones((1, 2)) * 400, np.ones((2, 1)))
    wsr_probe.run_curves(str(tmp_path / "a"), k=1)
    assert "200 steps between the checkpoints of steps 100 and 300, where the others are 100 apart" in capsys.readouterr().out


def test_the_probe_never_writes_into_a_run_folder_being_trained(tmp_path):
    """`wsr_probe.py curves` (and plasticity) on a run whose writer lock was held by its live training wrote curves.csv
    and probe/ into the live folder without a word (issue 55, item 5): refused in one line naming the writer; once
    the writer is gone the same command writes them."""
    import fcntl

    for step in (100, 200):
        write_checkpoint(str(tmp_path / "a"), step, np.ones((1, 2)) * step, np.ones((2, 1)))
    lock = open(tmp_path / "a" / "writer.lock", "w")
    lock.write("pid 1 on elsewhere")
    lock.flush()
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # (the training's lock, held as it trains)
    for probe in (wsr_probe.curves, wsr_probe.plasticity):
        with pytest.raises(SystemExit, match="is being written by pid 1 on elsewhere; one process at a time writes"):
            probe([str(tmp_path / "a")], out=str(tmp_path / "out"))
    assert not (tmp_path / "a" / "curves.csv").exists() and not (tmp_path / "a" / "probe").exists()
    lock.close()
    wsr_probe.curves([str(tmp_path / "a")], out=str(tmp_path / "out"))
    assert (tmp_path / "a" / "curves.csv").exists()
