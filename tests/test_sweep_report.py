"""sweep.py and report.py. Bugs caught: a sweep that restarts a killed run instead of resuming it,
or reruns a finished one; a requeued SLURM job (submitit) that does not resume; report numbers
normalized by the wrong reference, averaged over the wrong evaluations or seeds, runs of different
settings or step counts averaged together, an IQM or probability of improvement computed wrongly,
and unfinished or missing runs dropped without a word."""

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict

import numpy as np
import pytest
import tyro

import plad_sac_jax as psac
from plad_utils.events import SummaryWriter
import report
from plad_utils import report_plots, report_runs, report_scores
import sweep

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# --- report.py on synthetic runs with known values -------------------------------------------------


def write_run(root, name, env, method, seed, evals, total=3000, done=True, scalars=None, **flags):
    """A run folder as the SAC script writes it: resolved args.json, eval/episodic_return events at
    steps 750, 1500, ..., the events of `scalars` ({tag: {step: value}}), and done.json if finished."""
    args = psac.resolve_args(psac.Args(env_id=env, prune_method=method, seed=seed, total_timesteps=total,
                                       target_sparsity=None if method == "dense" else 0.9, **{"learning_starts": 500, **flags}))
    run_dir = os.path.join(root, name)
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "args.json"), "w") as f:
        json.dump(asdict(args), f)
    writer = SummaryWriter(run_dir)
    for i, value in enumerate(evals):
        writer.add_scalar("eval/episodic_return", value, 750 * (i + 1))
    for tag, points in (scalars or {}).items():
        for step, value in points.items():
            writer.add_scalar(tag, value, step)
    writer.close()
    if done:
        with open(os.path.join(run_dir, "done.json"), "w") as f:
            json.dump({"total_timesteps": total}, f)
    return run_dir


H, P = "HalfCheetah-v4", "Hopper-v4"
# Final performance with --last-evals 2 = the mean of the last two values.
# HalfCheetah: dense 300 and 400 (reference 350); plad 350 -> 100%, 140 -> 40%; magnitude 175 -> 50%, 210 -> 60%
# Hopper:      dense 1000 and 3000 (reference 2000); plad 2400 -> 120%, 1600 -> 80%; magnitude 1800 -> 90%, 1000 -> 50%
RUNS = [(H, "dense", 1, [0, 100, 200, 400]), (H, "dense", 2, [0, 100, 300, 500]),
        (H, "plad", 1, [0, 100, 350, 350]), (H, "plad", 2, [0, 100, 140, 140]),
        (H, "magnitude", 1, [0, 100, 175, 175]), (H, "magnitude", 2, [0, 100, 210, 210]),
        (P, "dense", 1, [0, 500, 1000, 1000]), (P, "dense", 2, [0, 500, 3000, 3000]),
        (P, "plad", 1, [0, 500, 2400, 2400]), (P, "plad", 2, [0, 500, 1600, 1600]),
        (P, "magnitude", 1, [0, 500, 1800, 1800]), (P, "magnitude", 2, [0, 500, 1000, 1000])]


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    runs = root / "runs"
    for env, method, seed, evals in RUNS:
        write_run(runs, f"{env}__{method}__s{seed}", env, method, seed, evals)
    write_run(runs, f"{H}__rigl__s1", H, "rigl", 1, [0, 100], done=False)  # killed at step 1500
    with open(root / "sweep.json", "w") as f:  # the sweep knows two more runs: one failed, one never started
        json.dump({"runs": {f"{P}__rigl__s1": {"status": "pending", "method": "rigl"},
                            f"{P}__rigl__s2": {"status": "failed", "returncode": 3, "log": "logs/x.log", "method": "rigl"}}}, f)
    return root


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_report_numbers_on_synthetic_runs(synthetic, tmp_path):
    out = report.main([str(synthetic), "--last-evals", "2", "--out", str(tmp_path), "--bootstrap-reps", "200", "--no-plots"])
    cells = {(r["env"], r["method"]): r for r in read_csv(os.path.join(out, "report.csv"))}
    expected = {(H, "plad"): (70.0, 42.4264), (H, "magnitude"): (55.0, 7.0711), (P, "plad"): (100.0, 28.2843),
                (P, "magnitude"): (70.0, 28.2843), (H, "dense"): (100.0, 20.2031), (P, "dense"): (100.0, 70.7107)}
    for key, (mean, std) in expected.items():
        assert float(cells[key]["normalized_mean"]) == pytest.approx(mean, abs=1e-3), key
        assert float(cells[key]["normalized_std"]) == pytest.approx(std, abs=1e-3), key  # sample std over 2 seeds
        assert cells[key]["n"] == "2"
    assert float(cells[(H, "dense")]["final_mean"]) == pytest.approx(350.0)
    assert cells[(H, "plad")]["paper_mean"] == "99.2"  # Table 2, 0.9, beside our value
    assert (H, "rigl") not in cells  # unfinished: not counted ...
    text = open(os.path.join(out, "report.md")).read()
    assert f"{H}__rigl__s1: unfinished (last evaluation at step 1500 of 3000)" in text  # ... but listed
    assert f"{P}__rigl__s1: no run folder yet" in text and f"{P}__rigl__s2: failed (exit 3" in text
    assert "| plad | 70.0 ± 42.4 (n=2) [paper 99.2 ± 4.0 at 1M, 5 seeds] |" in text  # (3000 steps, 2 seeds here)
    assert text.splitlines()[2].startswith("**Not the paper's protocol: 3,000 steps per run and 2 seeds per cell")
    assert 'this "95%" interval held the true value 90% at 3 runs per env, 92% at 5' in text  # (its measured coverage)
    # rliable: IQM over the 4 scores of each method (2 envs x 2 seeds) = the mean of the middle two;
    # P(plad > magnitude) = the mean over envs of P(x > y) over all seed pairs: (2/4 + 3/4) / 2
    agg = {(r["kind"], r["method"]): float(r["value"]) for r in read_csv(os.path.join(out, "aggregates.csv"))}
    assert agg[("iqm", "plad")] == pytest.approx((80 + 100) / 2)  # (in % of dense SAC, as report.md)
    assert agg[("iqm", "magnitude")] == pytest.approx((50 + 60) / 2)
    assert agg[("probability_of_improvement", "plad > magnitude")] == pytest.approx(0.625)


def test_report_at_step_scores_runs_as_they_were(synthetic, tmp_path):
    """--at-step 2250: the last two evaluations at or before 2250 (steps 1500 and 2250): HalfCheetah
    dense (100+200)/2 and (100+300)/2, reference 175; plad seed 1 (100+350)/2 = 225 -> 128.57%."""
    out = report.main([str(synthetic), "--last-evals", "2", "--at-step", "2250", "--out", str(tmp_path), "--no-plots",
                       "--bootstrap-reps", "50"])
    cells = {(r["env"], r["method"]): r for r in read_csv(os.path.join(out, "report.csv"))}
    assert float(cells[(H, "plad")]["normalized_mean"]) == pytest.approx((225 / 175 + 120 / 175) / 2 * 100)
    assert "has not reached step 2250 (last evaluation at step 1500)" in open(os.path.join(out, "report.md")).read()


def test_report_keeps_other_settings_apart_and_refuses_mixed_steps(tmp_path):
    runs = tmp_path / "runs"
    for env, method, seed, evals in RUNS[:4]:
        write_run(runs, f"{env}__{method}__s{seed}", env, method, seed, evals)
    write_run(runs, "other_eps", H, "plad", 3, [0, 0, 0, 0], dwr_eps=1e-3)  # another setting: its own row
    out = report.main([str(tmp_path), "--last-evals", "2", "--out", str(tmp_path / "a"), "--no-plots", "--bootstrap-reps", "50"])
    cells = {(r["method"], r["variant"]): r for r in read_csv(os.path.join(out, "report.csv"))}
    assert float(cells[("plad", "")]["normalized_mean"]) == pytest.approx(70.0)
    assert cells[("plad (--dwr-eps 0.001)", "")]["n"] == "1" and cells[("plad", "")]["paper_mean"] == "99.2"
    write_run(runs, "longer", H, "plad", 4, [0] * 8, total=6000, dwr_eps=1e-3)  # (evaluations to its end)
    with pytest.raises(SystemExit, match="mixes runs of 3000 and 6000 steps"):
        report.main([str(tmp_path), "--out", str(tmp_path / "b"), "--no-plots"])
    assert not (tmp_path / "b").exists()  # refused before anything is written


def test_report_at_common_step_reads_a_study_part_way(tmp_path):
    """--at-common-step: each env at the largest step all its runs reached, finished or not (issue 53's partial
    state). HalfCheetah's plad seed 2 is unfinished at step 2250, so the env is scored at 2250 with --last-evals 2:
    dense (100+200)/2 and (100+300)/2 (175), plad (100+350)/2 and (100+140)/2 -> (225+120)/2/175 = 98.57%; Hopper,
    all finished, at 3000 as without the flag. Caught: without it the unfinished run is dropped and its cell
    has one seed; a per-cell step would score plad at 2250 against a dense SAC at 3000."""
    runs = tmp_path / "runs"
    for env, method, seed, evals in RUNS[:4] + RUNS[6:10]:
        write_run(runs, f"{env}__{method}__s{seed}", env, method, seed, evals[:3] if (env, method, seed) == (H, "plad", 2)
                  else evals, done=(env, method, seed) != (H, "plad", 2))
    out = report.main([str(tmp_path), "--last-evals", "2", "--at-common-step", "--out", str(tmp_path / "r"),
                       "--no-plots", "--bootstrap-reps", "50"])
    cells = {(r["env"], r["method"]): r for r in read_csv(os.path.join(out, "report.csv"))}
    assert cells[(H, "plad")]["n"] == "2" and cells[(H, "plad")]["steps"] == "2250"
    assert float(cells[(H, "plad")]["normalized_mean"]) == pytest.approx((225 + 120) / 2 / 175 * 100)
    assert cells[(H, "dense")]["steps"] == "2250" and cells[(P, "plad")]["steps"] == "3000"
    assert float(cells[(P, "plad")]["normalized_mean"]) == pytest.approx(100.0)
    assert f"each env at the largest step all its runs have reached ({H} 2250, {P} 3000)" in \
        open(os.path.join(out, "report.md")).read()
    with pytest.raises(SystemExit, match="--at-step and --at-common-step: give one"):
        report.main([str(tmp_path), "--at-common-step", "--at-step", "1500", "--no-plots"])


def test_report_refuses_a_cell_against_a_dense_sac_of_another_step(tmp_path):
    """A 3000-step PlaD run against a 6000-step dense SAC was scored "at the counted step" (issue 55, item 3): it
    is refused in one line that names --at-step; --at-step 3000 scores both there."""
    runs = tmp_path / "runs"
    write_run(runs, "dense", H, "dense", 1, [0, 100, 200, 400, 500, 600, 700, 800], total=6000)
    write_run(runs, "plad", H, "plad", 1, [0, 100, 350, 350])
    with pytest.raises(SystemExit, match=r"scored at step 3000 and its env's dense SAC at step 6000: .*--at-step 3000"):
        report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r")])
    assert not (tmp_path / "r").exists()
    out = report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--at-step", "3000", "--last-evals", "2"])
    assert float(read_csv(os.path.join(out, "report.csv"))[1]["normalized_mean"]) == pytest.approx(350 / 300 * 100)


def test_report_says_how_many_evaluations_its_final_performance_averages(synthetic, tmp_path):
    """--last-evals 1000000 averaged all 21 evaluations under a header saying "the last 1000000" (issue 55, item 4)."""
    text = open(os.path.join(report.main([str(synthetic), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals",
                                          "1000000", "--bootstrap-reps", "50"]), "report.md")).read()
    assert "Final performance = mean of all of a run's evaluations (at most 4, fewer than --last-evals 1000000)" in text
    text = open(os.path.join(report.main([str(synthetic), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals",
                                          "4", "--at-step", "2250", "--bootstrap-reps", "50"]), "report.md")).read()
    assert "mean of all of a run's evaluations (at most 3, fewer than --last-evals 4) at or before step 2250" in text


@pytest.mark.parametrize("argv, message", [
    (["--bootstrap-reps", "99999999999999999999"], r"--bootstrap-reps must be an integer in \[1, 100000\]"),
    (["--bootstrap-reps", "1000000000"], r"--bootstrap-reps must be an integer in \[1, 100000\]")])
def test_report_bounds_its_counts(synthetic, tmp_path, argv, message):
    """--bootstrap-reps of 1e20 or 1e9 ended in ValueError or MemoryError (issue 55, item 10)."""
    with pytest.raises(SystemExit, match=message):
        report.main([str(synthetic), "--no-plots", "--out", str(tmp_path / "r")] + argv)
    assert not (tmp_path / "r").exists()


def test_report_pools_runs_from_before_an_output_flag_with_newer_ones(tmp_path):
    """Seed 1 from a version before --capture-video and --track (their args.json lack the keys), seed 2
    recorded videos and logged to W&B: the same experiment, one dense cell of two seeds. Caught: these
    flags made two "dense SAC settings" and the report refused to normalize (a 100k sweep pooled
    across sessions did)."""
    runs = tmp_path / "runs"
    old = write_run(runs, "dense_s1", H, "dense", 1, [0, 100, 200, 400])
    stored = json.load(open(os.path.join(old, "args.json")))
    for k in ("capture_video", "video_freq", "track", "wandb_project_name", "wandb_entity", "eval_model"):
        del stored[k]
    json.dump(stored, open(os.path.join(old, "args.json"), "w"))
    write_run(runs, "dense_s2", H, "dense", 2, [0, 100, 300, 500], capture_video=True, video_freq=5, track=True)
    write_run(runs, "plad_s1", H, "plad", 1, [0, 100, 350, 350])
    out = report.main([str(tmp_path), "--last-evals", "2", "--out", str(tmp_path / "r"), "--no-plots", "--bootstrap-reps", "50"])
    cells = {r["method"]: r for r in read_csv(os.path.join(out, "report.csv"))}
    assert cells["dense"]["n"] == "2" and cells["dense"]["variant"] == ""
    assert float(cells["plad"]["normalized_mean"]) == pytest.approx(100.0)  # 350 / mean(300, 400)


def test_report_names_each_reading_of_plad(tmp_path):
    """A run's label is what it ran, from its resolved arguments, with or without a sweep.json: the default
    (reference) reading is plad, the text's is plad-text, an ablation in the text's reading is plad-text with
    its flag; a run from before --plad-reading (no such key) is labelled by the values it ran (the text's
    defaults: plad-text), also where its old sweep.json calls it plad. Before, the sweep.json's name won."""
    runs = tmp_path / "runs"
    write_run(runs, "default", H, "plad", 1, [0, 1])
    write_run(runs, "text", H, "plad", 1, [0, 1], plad_reading="text")
    write_run(runs, "text_no_reset", H, "plad", 1, [0, 1], plad_reading="text", memory_reset=False)
    write_run(runs, "no_reset", H, "plad", 1, [0, 1], memory_reset=False)  # Table 1's ablation
    for name, reading in (("old", "text"), ("old_plain", "text"), ("old_reference", "reference")):
        old = write_run(runs, name, H, "plad", 1, [0, 1], plad_reading=reading)
        with open(os.path.join(old, "args.json")) as f:
            args = json.load(f)
        del args["plad_reading"]
        with open(os.path.join(old, "args.json"), "w") as f:
            json.dump(args, f)
    expected = {"default": "plad", "text": "plad-text", "text_no_reset": "plad-text (--no-memory-reset)",
                "no_reset": "plad-no-reset", "old": "plad-text", "old_plain": "plad-text", "old_reference": "plad"}
    assert {os.path.basename(r.path): r.method for r in report_runs.load_runs((str(tmp_path),))} == expected
    with open(tmp_path / "sweep.json", "w") as f:  # a sweep's names change nothing
        json.dump({"runs": {n: {"status": "done", "method": "plad"} for n in expected}}, f)
    assert {os.path.basename(r.path): r.method for r in report_runs.load_runs((str(tmp_path),))} == expected


def test_a_run_is_labelled_by_what_it_ran_never_by_a_guess(tmp_path):
    """Caught before: a copy's PlaD with --no-memory-reset --buffer-size 10000 was labelled plad-small-buffer (the
    paper's Fig. 6 row, which is --buffer-size 200000); a plad run given --plad-reading text after -- in sweep.py
    was reported as plad (the reference reading) under its sweep.json. Now: the sweep method whose flags give the
    run's settings exactly, else the method plus the flags in which the run differs from its defaults; at 100k the
    fixed refill is plad-refill-10k, at 1M it is plad itself (the two are one run there)."""
    copy = write_run(tmp_path, "copy", H, "plad", 1, [0, 1], memory_reset=False, buffer_size=10_000, exp_name="my_variant")
    small = write_run(tmp_path, "small", H, "plad", 1, [0, 1], memory_reset=False, buffer_size=200_000)
    swept = sweep.expand(sweep.Args(grid="custom", envs=(H,), methods=("plad",), sparsities=(0.9,), seeds=(1,),
                                    total_timesteps=3000), ["--plad-reading", "text", "--learning-starts", "500"])[0]
    from_sweep = os.path.join(tmp_path, "swept")
    os.makedirs(from_sweep)
    with open(os.path.join(from_sweep, "args.json"), "w") as f:
        json.dump(asdict(psac.resolve_args(tyro.cli(psac.Args, args=list(swept.flags)))), f)
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": {"swept": {"status": "done", "method": "plad"}}}))
    label = lambda path: report_runs.run_label(json.load(open(os.path.join(path, "args.json"))))  # noqa: E731
    assert label(copy) == "plad (--buffer-size 10000 --no-memory-reset)"
    assert label(small) == "plad-small-buffer" and label(from_sweep) == "plad-text"
    assert {r.method for r in report_runs.load_runs((str(tmp_path / "copy"),))} == {"my_variant/plad (--buffer-size 10000 --no-memory-reset)"}
    fixed = lambda total: report_runs.run_label(asdict(psac.resolve_args(psac.Args(  # noqa: E731
        env_id=H, total_timesteps=total, collection_after_reset=10_000))))
    assert (fixed(100_000), fixed(1_000_000)) == ("plad-refill-10k", "plad")


def test_report_lists_runs_it_cannot_read_or_count_and_never_crashes(tmp_path):
    """Before: garbage or a JSON list in args.json was a traceback; a folder whose runs had no
    evaluation (or --at-step past all of them) crashed in matplotlib after writing report.md."""
    runs = tmp_path / "runs"
    write_run(runs, "noeval", H, "dense", 1, [])  # as --eval-freq 0 writes it
    dqn_run = write_run(runs, "dqn", H, "dense", 1, [])  # the DQN script evaluates nothing while training
    with open(os.path.join(dqn_run, "args.json")) as f:
        args = json.load(f)
    with open(os.path.join(dqn_run, "args.json"), "w") as f:
        json.dump({**args, "target_network_frequency": 1000}, f)
    for name, text in (("garbage", "{not json"), ("a_list", "[1, 2]"), ("no_env", '{"seed": 1}')):
        (runs / name).mkdir()
        (runs / name / "args.json").write_text(text)
    for argv in ([str(tmp_path)], [str(tmp_path), "--at-step", "100000"]):
        out_dir = report.main(argv + ["--out", str(tmp_path / "out")])
        text = (tmp_path / "out" / "report.md").read_text()
        section = text[text.index("### Not counted"):]
        for name, why in (("garbage", "args.json cannot be read"), ("a_list", "not a JSON object"),
                          ("no_env", "has no 'env_id'"), ("noeval", "no evaluation"),
                          ("dqn", "a DQN run: no evaluations while training")):
            assert name in section and why in section, (name, section)
        assert out_dir == str(tmp_path / "out") and not (tmp_path / "out" / "curves.png").exists()


def test_a_finished_run_whose_events_end_early_is_not_counted(tmp_path):
    """Before: a run with done.json whose events file was cut short (a copy broken off, a lost file of a
    resumed run) was scored on whatever evaluations it still had, as if they were its last."""
    runs = tmp_path / "runs"
    write_run(runs, "dense", H, "dense", 1, [0, 100, 200, 400], eval_freq=750)
    write_run(runs, "cut", H, "plad", 1, [0, 500], eval_freq=750)  # done.json, evaluations up to step 1500 of 3000
    report.main([str(tmp_path), "--out", str(tmp_path / "out")])
    text = (tmp_path / "out" / "report.md").read_text()
    section = text[text.index("### Not counted"):]
    assert "cut: finished, but its events end at step 1500, before its last evaluation at step 3000" in section
    assert "| plad" not in text[:text.index("### Not counted")]


def test_report_reads_a_folder_of_links_to_runs_each_run_once(tmp_path):
    """Runs of two sweeps gathered as links in one folder: before, os.walk did not follow them and the
    report said there were no runs. A run linked twice (or reached by a link and by its own path) counts
    once, and a link back up to the folder does not loop; a linked run is labelled by what it ran."""
    write_run(tmp_path / "a" / "runs", "Hopper-v4__dense__s1", P, "dense", 1, [0, 100])
    write_run(tmp_path / "b" / "runs", "Hopper-v4__dense-layernorm__s1", P, "dense", 1, [0, 50], dwr=True,
              dwr_form="layernorm")
    (tmp_path / "b" / "sweep.json").write_text(json.dumps({"runs": {"Hopper-v4__dense-layernorm__s1": {
        "status": "done", "method": "dense-layernorm"}}}))
    links = tmp_path / "all"
    links.mkdir()
    os.symlink(tmp_path / "a" / "runs" / "Hopper-v4__dense__s1", links / "one")
    os.symlink(tmp_path / "a" / "runs" / "Hopper-v4__dense__s1", links / "one_again")
    os.symlink(tmp_path / "b" / "runs" / "Hopper-v4__dense-layernorm__s1", links / "two")
    os.symlink(links, links / "loop")
    records = report_runs.load_runs((str(links), str(tmp_path / "a")))
    assert sorted(r.method for r in records) == ["dense", "dense-layernorm"]


def test_report_refuses_an_out_that_is_not_a_folder(tmp_path):
    write_run(tmp_path / "runs", "d", H, "dense", 1, [0, 100])
    (tmp_path / "afile").write_text("")
    for out in (str(tmp_path / "afile"), "/proc/x"):
        with pytest.raises(SystemExit, match="--out .* is not a writable folder"):
            report.main([str(tmp_path), "--out", out, "--no-plots"])


def test_a_failed_report_keeps_the_previous_one_and_says_why_in_one_line(tmp_path, monkeypatch):
    """Before: --bootstrap-reps 0 was rliable's IndexError traceback, after the check of --out had
    already emptied the previous report.md; a file that cannot be written was a traceback too."""
    write_run(tmp_path / "runs", "d", H, "dense", 1, [0, 100])
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.md").write_text("the previous report")
    with pytest.raises(SystemExit, match=r"--bootstrap-reps must be an integer in \[1, 100000\], got 0"):
        report.main([str(tmp_path), "--out", str(out), "--no-plots", "--bootstrap-reps", "0"])
    with pytest.raises(SystemExit, match=r"--bootstrap-seed must be in \[0, 4294967295\], got -1"):  # (numpy's ValueError)
        report.main([str(tmp_path), "--out", str(out), "--no-plots", "--bootstrap-seed", "-1"])

    def broken(*args):
        raise RuntimeError("a fault while the tables are made")
    monkeypatch.setattr(report, "aggregates", broken)
    with pytest.raises(RuntimeError):
        report.main([str(tmp_path), "--out", str(out), "--no-plots"])
    assert (out / "report.md").read_text() == "the previous report"
    monkeypatch.undo()
    (out / "report.csv").mkdir()  # a path that cannot be written as a file, as a full disk cannot
    with pytest.raises(SystemExit, match="--out .*: the report cannot be written"):
        report.main([str(tmp_path), "--out", str(out), "--no-plots", "--bootstrap-reps", "50"])
    assert not (out / "report.csv.tmp").exists()  # (save_atomic cleans up after itself)


def test_report_shows_one_seed_without_a_spread(tmp_path):
    """A one-seed cell printed "351.1 ± 0.0 (n=1)" and its rliable CI [242.9, 242.9]."""
    runs = tmp_path / "runs"
    for env, method, seed, evals in RUNS:
        if seed == 1:
            write_run(runs, f"{env}__{method}__s{seed}", env, method, seed, evals)
    text = open(os.path.join(report.main([str(tmp_path), "--no-plots", "--last-evals", "2"]), "report.md")).read()
    assert "± 0.0" not in text and "116.7 (n=1)" in text and "n/a, 1 run per env" in text  # plad 350 of dense 300


def test_dense_layernorm_is_a_control_normalized_by_plain_dense_sac(tmp_path):
    """The reference reading's LayerNorms in dense SAC (the dense-layernorm control) must never be read as
    dense SAC, the 100% of an env: it gets its own label and row, in % of plain dense SAC."""
    runs = tmp_path / "runs"
    write_run(runs, "d1", H, "dense", 1, [0, 300])
    write_run(runs, "d2", H, "dense", 2, [0, 500])  # dense SAC: 400
    write_run(runs, "ln1", H, "dense", 1, [0, 600], dwr=True, dwr_form="layernorm")
    write_run(runs, "ln2", H, "dense", 2, [0, 200], dwr=True, dwr_form="layernorm")  # 100% and 50% of 400
    assert sorted(r.method for r in report_runs.load_runs((str(tmp_path),))) == ["dense", "dense", "dense-layernorm", "dense-layernorm"]
    text = open(os.path.join(report.main([str(tmp_path), "--no-plots", "--last-evals", "1"]), "report.md")).read()
    assert "| dense-layernorm | 100.0 ± 70.7 (n=2) |" in text and f"| {H} | 400.0 ± 141.4 | 2 |" in text
    assert "dense-layernorm" in sweep.METHODS and "--dwr-form" in sweep.METHODS["dense-layernorm"].flags


def test_paper_values_typed_from_the_tables():
    """Spot checks against the paper (cells read off Tables 1-5), and the table's shape: 4 envs x
    8 methods x 5 sparsities in Tables 2-5, 4 envs x 4 methods x 2 sparsities in Table 1."""
    rows = read_csv(report_scores.PAPER_RESULTS)
    assert sum(r["table"] != "Table 1" for r in rows) == 160 and sum(r["table"] == "Table 1" for r in rows) == 32
    values = report_scores.paper_values()
    assert values[(H, "plad", 0.9)][1:] == (99.2, 4.0)  # Table 2 ...
    assert report_scores.paper_values(prefer_table1=True)[(H, "plad", 0.9)][1:] == (99.2, 3.9)  # ... Table 1 prints 3.9
    assert report_scores.paper_values(prefer_table1=True)[("Ant-v4", "plad", 0.93)][1:] == (78.4, 7.5)  # Table 5: 73.9
    assert values[("Ant-v4", "rlx2", 0.93)][1:] == (20.2, 3.2)  # Table 5, RLx2 (1M)
    assert values[("Walker2d-v4", "rlx2-3m", 0.5)][1:] == (147.7, 8.9)
    assert values[(P, "plad-no-dwr", 0.93)][1:] == (78.8, 19.7)  # Table 1


# --- sweep.py ----------------------------------------------------------------------------------------


def test_sweep_grids_names_and_plans(tmp_path):
    """Deterministic names from the settings, dense once per env and seed, RLx2 (3M) three times as
    long, each reading of PlaD with its flag, a finished run skipped, a run
    with a checkpoint resumed, one without moved aside (not deleted) and started again."""
    args = sweep.tyro.cli(sweep.Args, args=["fig5", "--total-timesteps", "100000", "--seeds", "1"])
    runs = sweep.expand(args, [])
    assert len(runs) == 4 * (1 + 8 * 5)
    by_name = {r.name: r for r in runs}
    assert by_name["Ant-v4__rlx2-3m__0.93__s1"].total_timesteps == 300000
    assert "--target-sparsity" not in by_name["Ant-v4__dense__s1"].flags
    ref = sweep.expand(sweep.tyro.cli(sweep.Args, args=["repro", "--total-timesteps", "150000"]), [])
    ref = {r.name: r for r in ref}
    assert ref["Hopper-v4__plad-text__0.9__s2"].flags[:4] == ("--prune-method", "plad", "--plad-reading", "text")
    assert "--plad-reading" not in ref["Hopper-v4__plad__0.9__s2"].flags  # the script's default reading
    tagged = sweep.expand(args, ["--eval-freq", "10000"])[0].name
    assert tagged.startswith("HalfCheetah-v4__dense__s1__x") and tagged == sweep.expand(args, ["--eval-freq", "10000"])[0].name
    run = by_name["Hopper-v4__plad__0.9__s1"]
    run_dir = tmp_path / "runs" / run.name
    assert sweep.plan(run, str(tmp_path), args)[0] == "start"
    os.makedirs(run_dir / "checkpoints")
    action, cmd = sweep.plan(run, str(tmp_path), args)
    assert action == "start"  # a folder without a checkpoint ...
    sweep.move_aside(str(run_dir))
    assert os.path.isdir(f"{run_dir}.incomplete-1") and not run_dir.exists()  # ... is kept beside, not deleted
    os.makedirs(run_dir / "checkpoints")
    (run_dir / "checkpoints" / "step_00005000.msgpack").write_bytes(b"")
    action, cmd = sweep.plan(run, str(tmp_path), args)
    assert action == "resume" and cmd[-4:] == ["--resume", str(run_dir), "--total-timesteps", "100000"]
    (run_dir / "done.json").write_text(json.dumps({"total_timesteps": 100000}))
    assert sweep.plan(run, str(tmp_path), args)[0] == "skip"


def test_a_run_flag_after_the_double_dash_is_never_overridden_by_the_sweep(tmp_path):
    """`-- --keep-checkpoints 0` (keep every checkpoint, as wsr_probe.py needs) with the sweep's own checkpoint
    frequency: before, the sweep appended its `--keep-checkpoints 2` after it, and the last flag wins, so
    the run silently kept two."""
    def keep(argv, extra):
        runs = sweep.expand(sweep.tyro.cli(sweep.Args, args=argv), extra)
        cmd = sweep.plan(runs[0], str(tmp_path), sweep.tyro.cli(sweep.Args, args=argv))[1]
        return sweep.tyro.cli(psac.Args, args=cmd[2:]).keep_checkpoints, cmd
    grid = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "--total-timesteps", "100000"]
    assert keep(grid + ["--checkpoint-freq", "10000"], ["--keep-checkpoints", "0"])[0] == 0
    assert keep(grid, ["--keep-checkpoints", "5"])[0] == 5
    kept, cmd = keep(grid, [])
    assert kept == 2 and cmd[cmd.index("--checkpoint-freq") + 1] == "5000"  # the sweep's defaults, when nothing is given


def test_sweep_refuses_bad_input():
    for argv, message in ((["custom", "--envs", "Hopper-v4"], "grid custom needs --methods, --seeds"),
                          (["repro", "--methods", "plad", "sac"], "--methods sac: unknown; allowed: dense, dense-layernorm, plad"),
                          (["repro", "--sparsities", "1.0"], "--sparsities 1.0: a target sparsity must lie strictly"),
                          (["repro", "--retries", "-1"], "--retries must be >= 0"),
                          (["repro", "--total-timesteps", "0"], "--total-timesteps must be a positive"),  # was the 1M default
                          (["fig5", "--sps", "-5"], r"--sps must be a number of steps per second in \[0.01, 1e\+06\]"),  # negative core-hours
                          (["fig5", "--sps", "inf"], r"--sps must be .* got inf"),  # printed 0.0 core-hours (issue 55, item 6)
                          (["fig5", "--sps", "1e-300"], r"--sps must be .* got 1e-300"),  # a 300-digit number of them
                          (["repro", "--checkpoint-freq", "0"], "--checkpoint-freq must be a positive"),
                          (["repro", "--status-freq", "0"], "--status-freq must be a positive"),  # a table every poll
                          (["repro", "--launcher", "slurm", "--timeout-min", "0"], "--timeout-min must be a positive"),
                          (["repro", "--launcher", "slurm", "--signal-delay-s", "50000"], "--signal-delay-s must be in"),
                          (["repro", "--launcher", "slurm", "--max-timeouts", "-1"], "--max-timeouts must be >= 0"),
                          # (SLURM signals up to 30 s early: a requeued job signalled at its start was killed, not requeued)
                          (["repro", "--launcher", "slurm", "--timeout-min", "2", "--signal-delay-s", "90"],
                           r"--signal-delay-s must be in \[0, --timeout-min x 60 - 60 = 60\], got 90"),
                          (["repro", "--seeds", "-1"], r"--seed must be in \[0, 2147483647\], got -1"),  # numpy's traceback in every run
                          (["table1", "--envs"], "--envs given without a value"),  # ran all of Table 1's envs
                          (["custom", "--envs", "Hopper-v4", "--methods", "--seeds", "1"], "--methods given without")):  # 0 runs
        with pytest.raises(SystemExit, match=message):
            sweep.main(argv + ["--dry-run"])


def test_a_slurm_run_that_needs_more_jobs_than_its_requeues_allow_is_said(capsys, tmp_path):
    """submitit requeues a job at its time limit 3 times by default: a 1M Hopper run (~2.8 h at the table's SPS) in
    jobs of 30 minutes stopped unfinished after 4 of them, without a word. --max-timeouts sets it, and the sweep
    says before it submits when a run needs more jobs than it allows."""
    grid = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "--launcher", "slurm", "--timeout-min",
            "30", "--sweep-dir", str(tmp_path / "sw"), "--dry-run"]
    sweep.main(grid + ["--max-timeouts", "3"])
    assert "needs about 7 jobs of --timeout-min 30 at 101 steps/s, more than --max-timeouts 3 requeues allow" in \
        capsys.readouterr().out
    sweep.main(grid)  # (50 by default)
    assert "warning" not in capsys.readouterr().out


def test_flags_after_the_double_dash_never_change_what_a_run_is():
    """Flags after -- come last in each run's command, and the last flag wins: before, `-- --seed 7` or
    `-- --env-id Ant-v4` trained every run of the grid on that seed or env under its name's own
    (Hopper-v4__dense__s1 was an Ant run), and `-- --dwr` made plad-no-dwr PlaD with DWR."""
    grid = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "plad-no-dwr", "--sparsities", "0.9", "--seeds", "1",
            "--dry-run"]
    for extra, message in ((["--seed", "7"], "--seed after -- would override what the sweep gives each run"),
                           (["--env-id=Ant-v4"], "--env-id=Ant-v4 after --"), (["--total_timesteps", "5"], "--total_timesteps"),
                           (["--prune-method", "rigl"], "--prune-method"), (["--target-sparsity", "0.5"], "--target-sparsity"),
                           (["--run-name", "x"], "--run-name"), (["--runs-dir", "x"], "--runs-dir"),
                           (["--resume", "x"], "--resume"),
                           (["--dwr"], "--dwr after -- sets what method plad-no-dwr sets itself")):
        with pytest.raises(SystemExit, match=message):
            sweep.main(grid + ["--"] + extra)


def test_sweep_refuses_a_sweep_dir_it_cannot_make(tmp_path):
    """--sweep-dir under a file (or on a read-only disk) gave makedirs' traceback."""
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match="--sweep-dir '.*/file/sweep' is not a writable folder"):
        sweep.main(["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1",
                    "--sweep-dir", str(tmp_path / "file" / "sweep")])


def test_sweep_refuses_slurm_without_sbatch(tmp_path, monkeypatch):
    """Without SLURM, submitit's AutoExecutor quietly ran every job of `--launcher slurm` on this machine,
    one after another (a 1M-step run started where a submission was asked for)."""
    monkeypatch.setenv("PATH", str(tmp_path))  # (no sbatch on it)
    sweep_dir = tmp_path / "sweep"
    with pytest.raises(SystemExit, match="--launcher slurm: no sbatch on this machine's PATH"):
        sweep.main(["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "--launcher", "slurm",
                    "--sweep-dir", str(sweep_dir)])
    assert not sweep_dir.exists()


def test_sweep_schedules_a_repeated_seed_once():
    """`--seeds 1 1 --workers 2` scheduled one run twice: two processes wrote one run folder."""
    args = sweep.tyro.cli(sweep.Args, args=["custom", "--envs", "Hopper-v4", "Hopper-v4", "--methods", "dense", "plad",
                                            "dense", "--sparsities", "0.9", "0.9", "--seeds", "1", "1", "2"])
    names = [r.name for r in sweep.expand(args, [])]
    assert len(names) == len(set(names)) == 4  # 2 seeds x (dense, plad 0.9)


def test_sweep_refuses_a_file_as_its_folder_and_bad_run_flags_before_starting(tmp_path):
    a_file = tmp_path / "f"
    a_file.write_text("")
    with pytest.raises(SystemExit, match="is a file, not a folder"):
        sweep.main(["repro", "--sweep-dir", str(a_file), "--dry-run"])
    for extra, message in ((["--", "--bogus-flag"], "Unrecognized options: --bogus-flag"),
                           (["--envs", "Hopper-v9"], "'Hopper-v9' is not a registered"),
                           # only the first run's command was checked: a bad second env failed its runs
                           (["--envs", "Hopper-v4", "Hopper-v9"], "'Hopper-v9' is not a registered"),
                           # the dry run and the printed commands were not checked at all
                           (["--envs", "Hopper-v9", "--dry-run"], "'Hopper-v9' is not a registered"),
                           (["--envs", "Hopper-v9", "--launcher", "print"], "'Hopper-v9' is not a registered")):
        with pytest.raises(SystemExit, match=message):
            sweep.main(["custom", "--methods", "dense", "--seeds", "1", "--total-timesteps", "20000",
                        "--sweep-dir", str(tmp_path / "sw"), *(["--envs", "Hopper-v4"] if "--envs" not in extra else []), *extra])
    assert not (tmp_path / "sw").exists()  # refused before anything was written


def test_a_garbage_sweep_json_is_kept_aside(tmp_path, capsys):
    (tmp_path / "sweep.json").write_text("{not json")
    assert sweep.read_status(str(tmp_path)) == {} and (tmp_path / "sweep.json").exists()  # (report.py reads, moves nothing)
    assert sweep.read_status(str(tmp_path), keep_bad=True) == {}
    assert (tmp_path / "sweep.json.bad-1").read_text() == "{not json" and not (tmp_path / "sweep.json").exists()
    assert "kept as" in capsys.readouterr().out


TINY = ["--envs", "Hopper-v4", "--seeds", "1", "2", "--total-timesteps", "1500", "--checkpoint-freq", "300",
        "--", "--learning-starts", "200", "--batch-size", "32", "--hidden-dim", "32", "--eval-freq", "300",
        "--eval-episodes", "1", "--log-freq", "100", "--progress-freq", "100", "--track-wsr-freq", "300"]


def log_actions(sweep_dir, name):
    with open(os.path.join(sweep_dir, "logs", f"{name}.log")) as f:
        return [line.split()[2].rstrip(":") for line in f if line.startswith("# ")]


@pytest.mark.slow
def test_sweep_local_a_killed_run_resumes_and_finished_runs_are_skipped(tmp_path):
    sweep_dir = str(tmp_path / "sw")
    cmd = [sys.executable, "sweep.py", "custom", "--methods", "dense", "magnitude", "--sparsities", "0.9",
           "--workers", "2", "--retries", "0", "--sweep-dir", sweep_dir, *TINY]
    first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed, deadline = None, time.time() + 600
    while killed is None and time.time() < deadline and first.poll() is None:
        for name, s in sweep.read_status(sweep_dir).items():
            run_dir = os.path.join(sweep_dir, "runs", name)
            if (s["status"] == "running" and s.get("pid") and not os.path.exists(os.path.join(run_dir, "done.json"))
                    and os.path.exists(os.path.join(run_dir, "checkpoints", "step_00000300.msgpack"))):
                os.kill(s["pid"], signal.SIGKILL)  # a worker's run dies mid-run
                killed = name
                break
        time.sleep(0.2)
    out = first.communicate(timeout=600)[0]
    assert killed, out
    assert first.returncode == 1, out  # one failed run: the sweep says so ...
    status = sweep.read_status(sweep_dir)
    assert status[killed]["status"] == "failed" and status[killed]["returncode"] == -signal.SIGKILL
    assert sorted(s["status"] for s in status.values()) == ["done", "done", "done", "failed"]  # ... and the others went on
    second = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0, second.stdout + second.stderr
    for name in status:
        assert log_actions(sweep_dir, name) == (["start", "resume"] if name == killed else ["start"]), name
    log = open(os.path.join(sweep_dir, "logs", f"{killed}.log")).read()
    assert "resumed from" in log
    out = report.main([sweep_dir, "--no-plots", "--bootstrap-reps", "50"])
    cells = read_csv(os.path.join(out, "report.csv"))
    assert sorted((c["method"], c["n"]) for c in cells) == [("dense", "2"), ("magnitude", "2")]
    assert "### Not counted\n\nnone" in open(os.path.join(out, "report.md")).read()


@pytest.mark.slow
def test_sweep_slurm_path_requeues_and_resumes(tmp_path):
    """The SLURM launcher through submitit's local executor: the job gets submitit's preemption
    signal (SIGUSR2) after the run's first checkpoint, stops the run (which checkpoints), is
    requeued, and the requeued job resumes the run to its end."""
    sweep_dir = str(tmp_path / "sw")
    cmd = [sys.executable, "sweep.py", "custom", "--methods", "dense", "--launcher", "slurm", "--slurm-executor", "local",
           "--timeout-min", "30", "--sweep-dir", sweep_dir, *TINY]
    cmd.remove("2")  # one seed
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    name = "Hopper-v4__dense__s1__x" + sweep.hashlib.sha1(" ".join(TINY[TINY.index("--") + 1:]).encode()).hexdigest()[:6]
    log_path = os.path.join(sweep_dir, "logs", f"{name}.log")
    ckpt = os.path.join(sweep_dir, "runs", name, "checkpoints", "step_00000300.msgpack")
    deadline = time.time() + 600
    while not os.path.exists(ckpt) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    assert os.path.exists(ckpt)
    job_pid = int(open(log_path).readline().split("pid ")[1].split(")")[0])
    os.kill(job_pid, signal.SIGUSR2)  # what SLURM sends before a preemption or the time limit
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 0, out
    log = open(log_path).read()
    assert log_actions(sweep_dir, name) == ["start", "resume"], log
    assert "stopped by SIGTERM" in log and "resumed from" in log
    assert json.load(open(os.path.join(sweep_dir, "runs", name, "done.json")))["total_timesteps"] == 1500
    assert sweep.read_status(sweep_dir)[name]["status"] == "done"


def test_one_sweep_process_per_folder(tmp_path):
    """A second sweep.py on the same folder would start the same runs twice: it is refused."""
    held = sweep.hold_lock(str(tmp_path))
    with pytest.raises(SystemExit, match="another sweep.py is working on"):
        sweep.hold_lock(str(tmp_path))
    held.close()
    sweep.hold_lock(str(tmp_path)).close()  # free again once the first has ended


def test_worker_messages_stay_whole_lines(monkeypatch):
    """The local pool's workers report from their own threads; print() writes a message and its newline
    in two writes, so two workers starting at once once gave the log the line "... ETA ?start  ...".
    A stdout that yields between writes makes that interleaving happen whenever it can."""
    writes = []

    class SlowStdout:
        def write(self, text):
            time.sleep(0.002)
            writes.append(text)

        def flush(self):
            pass

    monkeypatch.setattr(sys, "stdout", SlowStdout())
    messages = [f"start  run{i}  [sweep 0m00s] done 0" for i in range(8)]
    threads = [threading.Thread(target=sweep.say, args=(m,)) for m in messages]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted("".join(writes).splitlines()) == sorted(messages)


def test_the_estimate_counts_no_more_workers_than_cores_or_runs(tmp_path, capsys, monkeypatch):
    """On 2 cores, --workers 5 divided the core-hours by 5, and one run's by 2: 5 pinned workers share
    the 2 cores, and one run uses one."""
    monkeypatch.setattr(sweep.os, "sched_getaffinity", lambda pid: {0, 1})
    for seeds, core_hours, hours in ((["1", "2", "3"], "3.0", "1.5"), (["1"], "1.0", "1.0")):
        sweep.main(["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", *seeds, "--workers", "5",
                    "--sps", "100", "--total-timesteps", "360000", "--sweep-dir", str(tmp_path / "s"), "--dry-run"])
        out = capsys.readouterr().out
        assert f"~{core_hours} CPU-core-hours" in out and f"(~{hours} h on this machine's pool)" in out, out


def test_a_sweep_counts_what_its_runs_have_left_and_never_shortens_one(tmp_path, capsys, monkeypatch):
    """The estimate counted a resumed run's whole length (the 1M HalfCheetah runs resumed at 600k: 7.3
    core-hours for ~5); a total below a run's newest checkpoint started every run to fail its resume."""
    monkeypatch.setattr(sweep.os, "sched_getaffinity", lambda pid: {0, 1})
    for seed in (1, 2):  # seed 1 stopped at 270000; seed 2 done (its last checkpoint at 270000 too)
        ckpts = tmp_path / "s" / "runs" / f"Hopper-v4__dense__s{seed}" / "checkpoints"
        ckpts.mkdir(parents=True)
        (ckpts / "step_00270000.msgpack").write_bytes(b"")
    (ckpts.parent / "done.json").write_text('{"total_timesteps": 360000}')
    base = ["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "2", "--sps", "100",
            "--sweep-dir", str(tmp_path / "s"), "--dry-run"]
    sweep.main(base + ["--total-timesteps", "360000"])
    assert "~0.2 CPU-core-hours" in capsys.readouterr().out  # 90000 steps at 100 SPS; it said 1.0
    with pytest.raises(SystemExit, match="--total-timesteps 200000: run Hopper-v4__dense__s1 has a checkpoint at step 270000"):
        sweep.main(base + ["--total-timesteps", "200000"])


def test_sweep_dry_run_knows_every_method(tmp_path, capsys):
    """A comment in MEASURED_SPS swallowed plad-text, plad-no-dwr and plad-no-reset: the dry run of
    any grid with them ended in a KeyError traceback."""
    sac_methods = [m for m in sweep.METHODS if m != "dqn-dense"]
    sweep.main(["custom", "--envs", "Hopper-v4", "--methods", *sac_methods, "--sparsities", "0.9", "--seeds", "1",
                "--sweep-dir", str(tmp_path / "s"), "--dry-run"])
    assert "core-hours" in capsys.readouterr().out


def test_report_shows_the_env_data_and_plasticity_of_each_cell_and_plots_against_env_steps_taken(tmp_path):
    """The reference reading's refills are env steps outside the counter: a plad run that logged
    charts/extra_env_steps 500 at step 1000 and 1000 at 2000 took 3000 + 1000 env steps, 133.3% of
    dense SAC's 3000; the plasticity section averages the last --last-evals logged values per run,
    then shows mean ± std over the seeds; curves.png can be plotted against the env steps taken. Training
    FLOPs (charts/train_flops at the step scored) in % of dense SAC's, each the mean over the runs that logged
    them; - for a cell without them."""
    extra = {"charts/extra_env_steps": {1000: 500, 2000: 1000}, "charts/train_flops": {2000: 1e14, 3000: 3e14}}
    dormant = "plasticity/dormant_tau0.025_actor"
    for seed, last in ((1, (0.1, 0.3)), (2, (0.3, 0.5))):  # last two values: means 0.2 and 0.4 -> 0.300 ± 0.141
        write_run(tmp_path, f"plad{seed}", H, "plad", seed, [0, 100, 350, 350],
                  scalars={**extra, dormant: {1000: 0.9, 2000: last[0], 3000: last[1]}})
        write_run(tmp_path, f"dense{seed}", H, "dense", seed, [0, 100, 350, 350],
                  scalars={dormant: {1000: 0.0, 2000: 0.0, 3000: 0.0}, "charts/train_flops": {3000: 1e15 * seed}})
    write_run(tmp_path, "magnitude1", H, "magnitude", 1, [0, 100, 350, 350])  # (no train_flops: a run from before them)
    write_run(tmp_path, "dense3", H, "dense", 3, [0, 100, 350, 350])  # (nor this one: the cell's mean is over two)
    report.main([str(tmp_path), "--last-evals", "2", "--x", "env-steps-taken", "--bootstrap-reps", "50"])
    text = open(tmp_path / "report" / "report.md").read()
    # (plad took more env data: its score at equal data beside the counted one, at its 1500-step evaluation)
    assert "| HalfCheetah-v4 | plad 0.9 | 3000 | 4000 | 133.3% | 100.0 ± 0.0 / 14.3 ± 0.0 (1500, 1500) | - | 3e+14 | 20.0% |" in text
    assert "| HalfCheetah-v4 | dense | 3000 | 3000 | 100.0% | 100.0 ± 0.0 | - | 1.5e+15 (2 of 3 runs) | 100.0% |" in text
    assert "| HalfCheetah-v4 | magnitude 0.9 | 3000 | 3000 | 100.0% | 100.0 | - | - |" in text
    assert "| HalfCheetah-v4 | plad 0.9 (n=2) | 0.300 ± 0.141 |" in text
    rows = list(csv.DictReader(open(tmp_path / "report" / "plasticity.csv")))
    plad = next(r for r in rows if r["method"] == "plad" and r["metric"] == "dormant_tau0.025")
    assert float(plad["mean"]) == pytest.approx(0.3) and plad["network"] == "actor"
    assert float(next(r for r in csv.DictReader(open(tmp_path / "report" / "report.csv"))
                      if r["method"] == "plad")["env_steps_taken"]) == 4000
    for png in ("curves.png", "plasticity.png"):
        assert os.path.getsize(tmp_path / "report" / png) > 0
    assert not (tmp_path / "report" / "stability.png").exists()  # (no run logged the critics' losses)
    runs = report_runs.load_runs((str(tmp_path),))
    plad_run = next(r for r in runs if r.method == "plad")
    assert [report_runs.env_steps_taken(plad_run, s) for s in (750, 1500, 2250, 3000)] == [750, 2000, 3250, 4000]


def test_report_shows_fig4s_critic_loss_and_q_value_of_each_cell(tmp_path):
    """Fig. 4 (PlaD with and without DWR): per cell the critic loss and Q-value at the step scored, each
    run's last --last-evals logs of the twin critics' mean, then mean ± std over seeds; DQN's one
    Q-network (losses/td_loss, losses/q_values) where a run logged no twin critics; Fig. 24's policy
    distance; stability.png drawn. Catches: one twin only, the first logs instead of the last, a cell's
    seeds not pooled, a DQN run's losses not read."""
    for seed, (loss1, loss2, q1) in ((1, ({2000: 2, 3000: 4}, {2000: 4, 3000: 6}, 100)),  # means 3, 5 -> 4
                                     (2, ({2000: 6, 3000: 8}, {2000: 8, 3000: 10}, 120))):  # 7, 9 -> 8: 6 ± 2.83
        scalars = {"losses/qf1_loss": {1000: 99, **loss1}, "losses/qf2_loss": {1000: 99, **loss2},
                   "losses/qf1_values": {2000: q1, 3000: q1}, "losses/qf2_values": {2000: 50, 3000: 50},
                   "plasticity/policy_distance": {2000: 0.1 * seed + 0.2, 3000: 0.1 * seed + 0.4}}  # 0.4, 0.5
        write_run(tmp_path, f"plad{seed}", H, "plad", seed, [0, 100, 350, 350], scalars=scalars)
        write_run(tmp_path, f"nodwr{seed}", H, "plad", seed, [0, 100, 350, 350], dwr=False,
                  scalars={tag: {step: 10 * v for step, v in points.items()} for tag, points in scalars.items()})
    write_run(tmp_path, "dense1", H, "dense", 1, [0, 100, 350, 350], scalars={"losses/td_loss": {2000: 1.5, 3000: 2.5}})
    report.main([str(tmp_path), "--last-evals", "2", "--bootstrap-reps", "50"])
    text = open(tmp_path / "report" / "report.md").read()
    assert "| HalfCheetah-v4 | plad 0.9 (n=2) | 6 ± 2.83 | 80 ± 7.07 | 0.45 ± 0.0707 |" in text  # Q: (100+50)/2, (120+50)/2
    assert "| HalfCheetah-v4 | plad-no-dwr 0.9 (n=2) | 60 ± 28.3 | 800 ± 70.7 | 4.5 ± 0.707 |" in text
    assert "| HalfCheetah-v4 | dense (n=1) | 2 | - | - |" in text
    assert os.path.getsize(tmp_path / "report" / "stability.png") > 0


# --- Reports that never pool what differs (each case was pooled or scored silently before) ---------------


def test_the_same_seed_twice_in_a_cell_is_refused(tmp_path):
    """Two copies of one run (same settings, same seed) were counted as two seeds: "seeds 2, std 0.0"."""
    for copy in ("a", "b"):
        write_run(tmp_path / copy, f"{H}__dense__s1", H, "dense", 1, [0, 100, 200, 400])
    with pytest.raises(SystemExit, match=f"cell {H} / dense has seed 1 more than once"):
        report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r")])


def test_another_network_than_dense_sacs_and_a_sparsity_not_reached_are_shown(tmp_path):
    """A run at --hidden-dim 1 was "142.2% of dense SAC" against dense runs at 256, labelled with neither the
    width nor the sparsity it reached (0.72 of a 0.999999 target)."""
    write_run(tmp_path, "dense", H, "dense", 1, [0, 100, 200, 400])
    write_run(tmp_path, "narrow", H, "plad", 1, [0, 100, 300, 300], hidden_dim=1,
              scalars={"sparsity/actor": {3000: 0.72}, "sparsity/critic": {3000: 0.72}})
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals", "2"])
    text = (tmp_path / "r" / "report.md").read_text()
    assert "hidden_dim=1 (dense: 256)" in text and "(sparsity 0.720 / 0.720)" in text


def test_a_score_is_shown_with_the_sparsity_its_networks_had_where_it_was_scored(tmp_path):
    """plad-refill-10k 0.9 at 100k was scored at equal data at 60-70k, where its networks were 0.78-0.84 sparse,
    and every table said "0.9" (issue 56, item 1). Here refills put PlaD past dense SAC's 3000 env steps after
    counted step 1500, so with --last-evals 2 it is scored at its evaluations of 750 and 1500, where its actor was
    0.3 and 0.6 sparse and its critic 0.2 and 0.4: 0.450 / 0.300, short of the 0.9 by more than 0.01, said in the
    sentence; the counted step's 0.875 / 0.85 in the env-data table beside it."""
    for seed, evals in ((1, [0, 100, 200, 400]), (2, [0, 100, 300, 500])):
        write_run(tmp_path, f"dense{seed}", H, "dense", seed, evals)
    sparsity = {"sparsity/actor": {750: 0.3, 1500: 0.6, 2250: 0.85, 3000: 0.9},
                "sparsity/critic": {750: 0.2, 1500: 0.4, 2250: 0.8, 3000: 0.9}, "charts/extra_env_steps": {1600: 1000}}
    for seed, evals in ((1, [0, 300, 350, 350]), (2, [0, 200, 140, 140])):
        write_run(tmp_path, f"plad{seed}", H, "plad", seed, evals, scalars=sparsity)
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals", "2", "--bootstrap-reps", "50"])
    text = (tmp_path / "r" / "report.md").read_text()
    assert f"| {H} | plad 0.9 | 3000 | 2 | equal data | 0.450 / 0.300 |" in text
    assert "2 seeds against 2; scored at sparsity 0.450 / 0.300, short of its 0.9)" in text
    assert "| plad @ 0.9 | 0.450 / 0.300 | 1 |" in text  # the IQM's row
    assert "| (0.875, 0.850) / (0.450, 0.300) |" in text  # counted / at equal data


def test_a_cell_that_took_more_env_data_is_scored_at_equal_data_too(tmp_path):
    """The report said a cell took 140% of dense SAC's env data and left the equal-data score to a script in
    docs/. Here PlaD's refills put it at 3000 env steps by counted step 1500: at equal data (3000 env steps) it
    is scored by its evaluation of step 1500 (mean of its last 2 by then: 0, 100 -> 50), dense SAC at 3000 (200,
    400 -> 300): 16.7%, where the counted step gives 133.3% (300, 500 -> 400)."""
    write_run(tmp_path, "dense", H, "dense", 1, [0, 100, 200, 400])
    write_run(tmp_path, "plad", H, "plad", 1, [0, 100, 300, 500], scalars={"charts/extra_env_steps": {1000: 1500}})
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals", "2"])
    text = (tmp_path / "r" / "report.md").read_text()
    line = next(x for x in text.split("### Environment data")[1].splitlines() if x.startswith(f"| {H} | plad 0.9"))
    assert "| 133.3 / 16.7 (1500) |" in line, line
    rows = list(csv.DictReader(open(tmp_path / "r" / "report.csv")))
    plad = next(r for r in rows if r["method"] == "plad")
    assert float(plad["normalized_equal_data_mean"]) == pytest.approx(16.667, abs=0.01)


def test_the_headline_of_a_cell_that_took_more_env_data_is_at_equal_data(tmp_path):
    """Caught before: a 2-run Hopper sweep read 127.3% of dense SAC in every headline table, aggregate and plot,
    and 33% at equal data only in the env-data table. Here two seeds of plad whose refills put them at 3000 env
    steps by counted step 1500: at equal data 50/300 and 100/300 of dense SAC (16.7%, 33.3%: mean 25.0), counted
    400/300 and 500/300 (133.3%, 166.7%: mean 150.0). Every headline is at equal data, the counted score beside it,
    labelled; a cell that took no more env data than dense SAC is scored at its counted step."""
    for seed in (1, 2):
        write_run(tmp_path, f"dense{seed}", H, "dense", seed, [0, 100, 200, 400])
        write_run(tmp_path, f"magnitude{seed}", H, "magnitude", seed, [0, 100, 300, 300])  # 100%, no refill
    write_run(tmp_path, "plad1", H, "plad", 1, [0, 100, 300, 500], scalars={"charts/extra_env_steps": {1000: 1500}})
    write_run(tmp_path, "plad2", H, "plad", 2, [100, 100, 400, 600], scalars={"charts/extra_env_steps": {1000: 1500}})
    report.main([str(tmp_path), "--out", str(tmp_path / "r"), "--last-evals", "2", "--bootstrap-reps", "50"])
    text = (tmp_path / "r" / "report.md").read_text()
    assert "| plad | 25.0 ± 11.8 (n=2) (counted 150.0 ± 23.6) [paper 99.2 ± 4.0 at 1M, 5 seeds] |" in text  # Tables 2-5
    assert "| plad | 0.9 | 25.0 ± 11.8 (n=2) (counted 150.0 ± 23.6)" in text  # Table 1's layout
    assert "| magnitude | 100.0 ± 0.0 (n=2) [paper" in text
    aggregate = next(x for x in text.splitlines() if x.startswith("| plad @ 0.9 |"))
    assert "| 25.0 |" in aggregate, aggregate  # (IQM of 2 scores: their mean)
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "r" / "report.csv"))}
    assert (float(rows["plad"]["score_mean"]), rows["plad"]["score_at"]) == (pytest.approx(25.0), "equal data")
    assert float(rows["plad"]["normalized_mean"]) == pytest.approx(150.0)
    assert rows["magnitude"]["score_at"] == "counted step"
    agg = {r["method"]: r for r in csv.DictReader(open(tmp_path / "r" / "aggregates.csv")) if r["kind"] == "iqm"}
    assert float(agg["plad"]["value"]) == pytest.approx(25.0) and agg["plad"]["unit"] == "% of dense SAC"
    assert report.Args(folders=()).x == "env-steps-taken"  # curves.png lines runs up at equal data by default


def test_a_sweep_never_starts_a_second_writer_beside_a_live_one(tmp_path, capsys):
    """After kill -9 of a sweep's parent its worker lives on; a rerun of the sweep resumed (or restarted) the
    same run beside it. The worker holds the run folder's lock: the rerun leaves that run to it, in one line."""
    import subprocess
    import sys as _sys
    run_dir = tmp_path / "runs" / f"Hopper-v4__dense__s1__x{hashlib.sha1(b'--learning-starts 500').hexdigest()[:6]}"
    run_dir.mkdir(parents=True)
    holder = subprocess.Popen([_sys.executable, "-c", "from plad_utils.run import hold_lock; import sys, time; hold_lock(sys.argv[1]); "
                               "print('held', flush=True); time.sleep(120)", str(run_dir)], cwd=ROOT, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        rc = sweep.main(["custom", "--envs", "Hopper-v4", "--methods", "dense", "--seeds", "1", "--total-timesteps", "2000",
                         "--sweep-dir", str(tmp_path), "--retries", "0", "--workers", "1", "--", "--learning-starts", "500"])
        out = capsys.readouterr().out
        assert rc != 0 and f"busy   {run_dir.name}: its folder is being written by pid {holder.pid}" in out
        assert os.listdir(run_dir) == ["writer.lock"] and not os.path.exists(f"{run_dir}.incomplete-1")
    finally:
        holder.kill()
        holder.wait()


def test_each_cell_is_answered_against_dense_sac_by_a_ci_at_equal_data(tmp_path):
    """The report's first table answers "does it match dense SAC?" per env from a 95% CI (Welch's t-interval of a
    ratio of means). Bugs caught: the CI taken around the counted score of a cell that took more env data (here
    300% counted, 20% at equal data); a CI that leaves out dense SAC's own spread (a cell whose three runs score
    alike still has dense SAC's 200-400 in its interval); a normal quantile or the wrong degrees of freedom in
    place of Welch's t; an interval claimed from one seed. --last-evals 2: a run's final is its last two
    evaluations' mean. Dense SAC 300, 200, 400 (the 100% is 300: 100, 66.7, 133.3%, s = 33.3). By hand, PlaD at
    equal data 10, 20, 30% (s = 10): se^2 = 100/3 + 0.2^2 (33.3^2)/3 = 48.15, Welch's df = 3.48, t = 2.946, so
    20 ± 20.44; Static 100, 100, 100%: se^2 = 33.3^2/3, df = 2, t = 4.303, so 100 ± 82.80."""
    for seed, final in zip((1, 2, 3), (300, 200, 400)):
        write_run(tmp_path, f"dense{seed}", H, "dense", seed, [0, 100, final, final])
        write_run(tmp_path, f"static{seed}", H, "static", seed, [0, 100, 300, 300])  # 100% each
        write_run(tmp_path, f"magnitude{seed}", H, "magnitude", seed, [0, 100, 100 * seed + 50, 100 * seed + 50])
        # by counted step 1500 the refills have taken 3000 env steps: at equal data 30, 60, 90 (10-30%)
        write_run(tmp_path, f"plad{seed}", H, "plad", seed, [30 * seed, 30 * seed, 900, 900],
                  scalars={"charts/extra_env_steps": {1000: 1500}})
    write_run(tmp_path, "rigl1", H, "rigl", 1, [0, 100, 300, 300])
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals", "2"])
    text = (tmp_path / "r" / "report.md").read_text()
    assert text.index("### Against dense SAC, per env") < text.index("(Tables 2-5 layout)")  # the first table
    first = text.split("### Against dense SAC, per env")[1].split("###")[0]
    rows = {line.split(" | ")[1]: line for line in first.splitlines() if line.startswith(f"| {H} | ")}
    assert "| equal data | - | 20.0 ± 10.0 | [-0.4, 40.4] |" in rows["plad 0.9"], rows["plad 0.9"]
    assert "| below (the CI is under 100%) |" in rows["plad 0.9"], rows["plad 0.9"]
    assert "| not told apart (the CI holds 100%) |" in rows["magnitude 0.9"], rows["magnitude 0.9"]
    assert "| 100.0 ± 0.0 | [17.2, 182.8] | not told apart" in rows["static 0.9"], rows["static 0.9"]
    assert "| 1 | counted step | - | 100.0 | - | no interval" in rows["rigl 0.9"], rows["rigl 0.9"]
    assert rows["rigl 0.9"].endswith("| 300.0 ± 100.0 (3 seeds) |"), rows["rigl 0.9"]  # dense SAC's 100%
    said = [line for line in first.splitlines() if line.startswith(f"- **{H}**")]  # the answer in one sentence
    assert len(said) == 1 and said[0].startswith(f"- **{H}**, 3000 steps: "), first
    assert "plad 0.9 is below dense SAC (20.0% at equal data, 95% CI [-0.4, 40.4], 3 seeds against 3)" in said[0], said
    assert "static 0.9 is not told apart from dense SAC (100.0%, 95% CI [17.2, 182.8], 3 seeds" in said[0], said
    assert "rigl 0.9 has no interval (100.0%, 1 seed against 3)" in said[0], said
    csv_rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "r" / "report.csv"))}
    assert float(csv_rows["plad"]["score_ci_low"]) == pytest.approx(-0.443, abs=0.001)
    assert float(csv_rows["plad"]["score_ci_high"]) == pytest.approx(40.443, abs=0.001)
    assert csv_rows["rigl"]["score_ci_low"] == "" and csv_rows["dense"]["score_ci_low"] == ""
    runs = {(r["method"], r["seed"]): r for r in csv.DictReader(open(tmp_path / "r" / "runs.csv"))}  # one row a run
    assert len(runs) == 13
    plad2 = runs[("plad", "2")]  # 900 at the counted step (300%), 60 at equal data (20%), by counted step 1500
    assert (float(plad2["final"]), float(plad2["score"]), plad2["score_at"]) == (900.0, pytest.approx(20.0), "equal data")
    assert (float(plad2["score_counted"]), plad2["equal_data_step"], plad2["env_steps_taken"]) == (300.0, "1500", "4500")
    assert runs[("static", "1")]["score_equal_data"] == "" and float(runs[("dense", "3")]["score"]) == pytest.approx(133.33, abs=0.01)


def test_a_resumed_run_is_read_as_it_resumed_without_a_warning(tmp_path, caplog):
    """A resumed run's events: the killed process logged to step 3000 after its checkpoint at 1500; the resumed
    process purges from step 1501 and logs 2250 and 3000 again. Bugs caught: the killed process's evaluations
    scored (a reader that ignores the purge); TensorBoard's reader printing "Detected out of order event.step likely
    caused by a TensorFlow restart" for every resumed run, which a newcomer took for a damaged run. With
    --last-evals 3: 100, 450, 450 (111.1% of 300); read without the purge, 400, 450, 450 (144.4%)."""
    write_run(tmp_path, "dense", H, "dense", 1, [0, 300, 300, 300])  # the 100% is 300
    run = write_run(tmp_path, "plad", H, "plad", 1, [0, 100, 200, 400])  # (the killed process's 2250 and 3000)
    time.sleep(0.01)  # (a later events file, as a resumed run's)
    writer = SummaryWriter(run, purge_step=1501)
    for step in (2250, 3000):
        writer.add_scalar("eval/episodic_return", 450, step)
    writer.close()
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--last-evals", "3"])
    rows = {r["method"]: r for r in csv.DictReader(open(tmp_path / "r" / "report.csv"))}
    assert float(rows["plad"]["score_mean"]) == pytest.approx(111.11, abs=0.01)
    assert not [r for r in caplog.records if "TensorFlow restart" in r.getMessage()]


def test_probability_of_improvement_is_rliables():
    """report_scores.probability_of_improvement is rliable's metric without a scipy call per env and resample. Bugs
    caught: ties counted as wins or not at all (rliable: a half), the mean over runs and envs mixed up, X and Y
    swapped."""
    from rliable import metrics
    rng = np.random.default_rng(0)
    for runs_x, runs_y, envs in ((5, 5, 3), (3, 4, 2), (2, 2, 1)):
        x, y = rng.integers(0, 4, size=(runs_x, envs)).astype(float), rng.integers(0, 4, size=(runs_y, envs)).astype(float)
        assert report_scores.probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
        assert report_scores.probability_of_improvement(x, x) == pytest.approx(0.5)
    x, y = np.array([[1.0, 5.0], [2.0, 6.0]]), np.array([[1.0, 0.0], [3.0, 0.0]])
    assert report_scores.probability_of_improvement(x, y) == pytest.approx((0.375 + 1.0) / 2)  # (env 1: 1 tie, 1 win of 4)


def test_the_aggregates_are_the_same_whatever_numpys_global_generator_holds(tmp_path):
    """rliable's stratified bootstrap draws from numpy's global generator, whatever random_state it is given: the
    same report gave a CI of [0.17, 0.92] once and [0.17, 1.00] the next time. Bug caught: a CI that changes with
    what ran before it in the process (here the global generator seeded 1, then 2)."""
    rng = np.random.default_rng(3)
    for env in (H, P):
        for seed in (1, 2, 3):
            for method in ("dense", "plad", "magnitude"):
                final = float(rng.uniform(100, 400))
                write_run(tmp_path / "runs", f"{env}__{method}__s{seed}", env, method, seed, [0, 50, final, final])
    texts = []
    for global_seed in (1, 2):
        np.random.seed(global_seed)
        report.main([str(tmp_path / "runs"), "--no-plots", "--out", str(tmp_path / f"r{global_seed}"),
                     "--bootstrap-reps", "300"])
        texts.append((tmp_path / f"r{global_seed}" / "aggregates.csv").read_text())
    assert texts[0] == texts[1]
    assert "probability_of_improvement,plad > magnitude" in texts[0]


def test_a_cells_ci_holds_the_true_value_95_times_in_100_at_3_seeds():
    """tools/ci_coverage.py on 400 simulated cells of 3 seeds each (normal scores, the method at 100% of dense SAC,
    dense SAC spread 0.30 of its mean, the method 0.10):
    report_scores.score_ci holds the true value 92-98% of the time (2000 trials: 93.9%), a percentile bootstrap about 75%.
    Bug caught: an interval that claims 95% and is too narrow (a bootstrap's, a normal quantile's, dense SAC's
    spread left out)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("ci_coverage", os.path.join(ROOT, "tools", "ci_coverage.py"))
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    c = tool.coverage(3, 400, 1.0, 0.30, 0.10, reps=500)  # (dense SAC the more spread: its spread must count)
    assert 0.92 <= c["welch"][0] <= 0.98, c
    assert c["boot"][0] < 0.85, c  # (the tool's comparison still shows what it says)


def test_a_sweep_part_way_through_still_gets_its_probability_of_improvement(tmp_path):
    """The 100k study with 3 seeds of plad on one env and 2 of the other refill lost its probability-of-improvement
    table (the pair needed as many runs of both). Both are now taken at the seeds they share, the lowest: here plad
    beats magnitude on every pair of seeds 1-2 on both envs (P = 1), and the table says 2 runs per env."""
    for env in (H, P):
        for seed in (1, 2, 3):
            write_run(tmp_path, f"{env}__dense__s{seed}", env, "dense", seed, [0, 100, 300, 300])
            write_run(tmp_path, f"{env}__plad__s{seed}", env, "plad", seed, [0, 100, 400 + seed, 400 + seed])
    for env, seeds in ((H, (1, 2)), (P, (1, 2, 3))):
        for seed in seeds:
            write_run(tmp_path, f"{env}__magnitude__s{seed}", env, "magnitude", seed, [0, 100, 200 + seed, 200 + seed])
    report.main([str(tmp_path), "--no-plots", "--out", str(tmp_path / "r"), "--bootstrap-reps", "200"])
    text = (tmp_path / "r" / "report.md").read_text()
    assert "| plad @ 0.9 > magnitude @ 0.9 | 2 | 2 | 1.00 |" in text, text.split("### Probability")[-1][:600]


def test_one_method_has_one_colour_in_every_panel_of_every_figure(tmp_path, monkeypatch):
    """plad was blue on HalfCheetah and orange on Walker2d, where dense-layernorm came first in the panel's own
    colour cycle (issue 56, item 3); sparsity.png, which has no dense-layernorm, coloured it a third way. Each
    label's line is drawn in one colour in curves.png, stability.png and sparsity.png; dense SAC black."""
    scalars = {"losses/qf1_loss": {1000: 1.0, 2000: 2.0}, "losses/qf2_loss": {1000: 1.0, 2000: 2.0}}
    for env in (H, "Walker2d-v4"):
        for method in ("dense", "plad", "rigl") + (("dense-layernorm",) if env != H else ()):
            flags = {"dwr": True, "dwr_form": "layernorm"} if method == "dense-layernorm" else {}
            write_run(tmp_path, f"{env}_{method}", env, "dense" if method == "dense-layernorm" else method, 1,
                      [0, 100, 200, 300], scalars=scalars, **flags)
    figures = []
    monkeypatch.setattr(report_plots, "save_figure", lambda fig, path: figures.append(fig))
    report.main([str(tmp_path), "--out", str(tmp_path / "r"), "--bootstrap-reps", "50"])
    seen = {}
    for fig in figures:
        for ax in fig.axes:
            for line in ax.get_lines() + [c.lines[0] for c in ax.containers if hasattr(c, "lines")]:
                label = line.get_label().split(" (n=")[0].replace(" 0.9", "")
                if not label.startswith("_"):
                    seen.setdefault(label, set()).add(line.get_color())
    assert {"plad", "rigl", "dense", "dense-layernorm"} <= set(seen), seen
    assert all(len(colours) == 1 for colours in seen.values()), seen
    assert seen["dense"] == {"#000000"} and seen["plad"] != seen["rigl"]
