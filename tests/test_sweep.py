"""Tests of train/sweep.py: the 135-run grid, filters, skip/resume/restart rules, the local queue
(with a fake runner: no training here) and the SLURM array script."""

import json
import pathlib
import subprocess
import sys

import pytest

TRAIN = pathlib.Path(__file__).resolve().parents[1] / "train"
sys.path.insert(0, str(TRAIN))
import rapid  # noqa: E402
import sweep  # noqa: E402


def test_dry_run_lists_the_135_commands(tmp_path, capsys):
    lines = sweep.main(["--root", str(tmp_path), "--dry-run"])
    assert len(lines) == 135 == len(set(lines))
    assert all(line.startswith("[new] python ") and "train/rapid.py --config " in line for line in lines)
    out = capsys.readouterr().out.splitlines()
    assert out == lines
    names = {(r.task, r.name, r.seed) for r in sweep.grid()}
    assert len(names) == 135
    assert {r.name for r in sweep.grid()} == {"C1", "C2", "C3", "C4", "C5", "C3-two", "C5-px32", "C5-px64", "C5-encoder"}
    assert sum("--feature-res 32" in line for line in lines) == 15
    assert sum("--sample-features encoder" in line for line in lines) == 15


def test_every_command_parses_into_its_preset(tmp_path):
    for r in sweep.grid(seeds=[0]):
        cmd = sweep.command(r, tmp_path, ["--total-steps", "1000"])
        args = rapid.parse_args(cmd[2:])
        assert args.config == sweep.CONFIGS[r.name][0] and args.env == r.task and args.seed == 0
        assert args.run_dir == str(tmp_path / f"{r.task}-{r.name}-s0") and args.total_steps == 1000
    variant = rapid.parse_args(sweep.command(sweep.Run("FrankaSoccer-v0", "C5-px64", 1), tmp_path, [])[2:])
    assert variant.feature_res == 64 and variant.sampling == "representative" and variant.preset_overrides == ["feature_res"]


def test_filters(tmp_path):
    lines = sweep.main(["--root", str(tmp_path), "--dry-run", "--tasks", "FrankaSoccer-v0", "--configs", "C3", "C5",
                        "--seeds", "1"])
    assert len(lines) == 2 and all("--env FrankaSoccer-v0 --seed 1" in line for line in lines)
    with pytest.raises(SystemExit):
        sweep.grid(configs=["C7"])
    with pytest.raises(SystemExit):
        sweep.grid(tasks=["FrankaFly-v0"])


def test_only_picks_configuration_seed_pairs_for_one_group(tmp_path):
    # the pairs of each task, in the grid's order, as one group of three
    lines = sweep.main(["--root", str(tmp_path), "--dry-run", "--tasks", "FrankaOpenDrawer-v0", "--only", "C5:1",
                        "C4:0", "C5:2", "--together", "3"])
    assert len(lines) == 1 and "group.py" in lines[0]
    members = [m for m in lines[0].split("--run ")[1:]]
    assert [("--config C4" in m, "--seed 0" in m) for m in members][0] == (True, True)
    assert sum("--config C5" in m for m in members) == 2 and "--seed 1" in members[1] and "--seed 2" in members[2]
    runs = sweep.grid(tasks=["FrankaSoccer-v0", "FrankaSweepInto-v0"], only=sweep.parse_only(["C3:0", "C5:2"]))
    assert [(r.task, r.name, r.seed) for r in runs] == [
        ("FrankaSoccer-v0", "C3", 0), ("FrankaSweepInto-v0", "C3", 0),
        ("FrankaSoccer-v0", "C5", 2), ("FrankaSweepInto-v0", "C5", 2)]
    for bad in (["C7:0"], ["C5"], ["C5:x"], ["C5:1", "C5:1"], [":1"]):
        with pytest.raises(SystemExit):
            sweep.parse_only(bad)
    with pytest.raises(SystemExit, match="leave out --configs"):
        sweep.main(["--root", str(tmp_path), "--dry-run", "--only", "C5:1", "--configs", "C5"])
    out = sweep.main(["--root", str(tmp_path), "--slurm", "--tasks", "FrankaSoccer-v0", "--only", "C5:1", "C4:0"])
    assert out["runs"] == 2 and "--only C5:1 C4:0 --run-index" in (tmp_path / "sweep.sbatch").read_text()


def test_group_flags_reach_group_py(tmp_path):
    # --stall-s and --stacked-updates are group.py's own: before the members in the dry run and the
    # real command, and refused without --together (a lone run has no group to stack)
    sel = ["--root", str(tmp_path), "--tasks", "FrankaPushButton-v0", "--configs", "C4", "--together", "3",
           "--stall-s", "300", "--stacked-updates"]
    lines = sweep.main(sel + ["--dry-run", "--", "--fast-schedule"])
    assert len(lines) == 1
    head = lines[0].split("--run ")[0]
    assert "group.py --stall-s 300 --stacked-updates" in head and lines[0].count("--run ") == 3
    fake = FakeRunner()
    runs = sweep.grid(tasks=["FrankaPushButton-v0"], configs=["C4"], seeds=[0, 1, 2])
    sweep.run_queue(runs, tmp_path / "q", ["--fast-schedule"], jobs=1, gpus=[], runner=fake, together=3,
                    group_opts=sweep.group_options(300, True))
    (cmd, _), = fake.calls
    assert cmd[1].endswith("group.py") and cmd[2:5] == ["--stall-s", "300", "--stacked-updates"]
    assert sum(a == "--run" for a in cmd) == 3
    for flags in (["--stacked-updates"], ["--stall-s", "60"]):
        with pytest.raises(SystemExit, match="need --together"):
            sweep.main(["--root", str(tmp_path), "--dry-run", *flags])


def _fake_runs(root):
    """done, interrupted (checkpoint), dead before its first checkpoint, and new."""
    runs = sweep.grid(tasks=["FrankaOpenDrawer-v0"], configs=["C1", "C3", "C4", "C5"], seeds=[0])
    done, resume, failed, _new = (sweep.run_dir(root, r) for r in runs)
    for d in (done, resume, failed):
        d.mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps({"complete": True}))
    (resume / "summary.json").write_text(json.dumps({"complete": False}))   # e.g. out of VLM credits
    (resume / "checkpoint.pt").write_bytes(b"x")
    (failed / "labels.jsonl").write_text("{}\n")
    return runs


def test_states_and_resume_commands(tmp_path):
    runs = _fake_runs(tmp_path)
    assert [sweep.state_of(sweep.run_dir(tmp_path, r)) for r in runs] == ["done", "resume", "failed", "new"]
    cmd = sweep.command(runs[1], tmp_path, ["--total-steps", "5"])
    assert cmd[2:] == ["--resume", str(sweep.run_dir(tmp_path, runs[1])), "--total-steps", "5"]
    lines = sweep.main(["--root", str(tmp_path), "--dry-run", "--tasks", "FrankaOpenDrawer-v0",
                        "--configs", "C1", "C3", "C4", "C5", "--seeds", "0"])
    assert [line.split("]")[0][1:] for line in lines] == ["done", "resume", "failed", "new"]


class FakeRunner:
    def __init__(self):
        self.calls = []

    def __call__(self, cmd, stdout=None, stderr=None, env=None, cwd=None):
        self.calls.append((cmd, env.get("CUDA_VISIBLE_DEVICES") if env else None))
        return subprocess.CompletedProcess(cmd, 0)


def test_queue_skips_resumes_restarts_and_pins_gpus(tmp_path):
    runs = _fake_runs(tmp_path)
    fake = FakeRunner()
    results = sweep.run_queue(runs, tmp_path, ["--total-steps", "5"], gpus=["0", "1"], runner=fake)
    assert {k: v["state"] for k, v in results.items()} == {r.label: s for r, s in
                                                          zip(runs, ["done", "resume", "failed", "new"])}
    assert len(fake.calls) == 3                                   # the finished run is skipped
    assert {gpu for _, gpu in fake.calls} <= {"0", "1"}
    for cmd, _ in fake.calls:
        assert cmd[-2:] == ["--device", "cuda"] and "--total-steps" in cmd
    resumed = [c for c, _ in fake.calls if "--resume" in c]
    assert len(resumed) == 1 and resumed[0][3] == str(sweep.run_dir(tmp_path, runs[1]))
    moved = list(tmp_path.glob(f"{runs[2].label}.failed-*"))       # the dead run moved aside, labels kept
    assert len(moved) == 1 and (moved[0] / "labels.jsonl").exists()
    assert (tmp_path / "logs" / f"{runs[3].label}.log").exists()

    cpu = FakeRunner()
    sweep.run_queue(runs[3:], tmp_path / "cpu", [], jobs=2, gpus=[], runner=cpu)
    assert cpu.calls[0][0][-2:] == ["--device", "cpu"] and cpu.calls[0][1] is None


def test_slurm_array_script(tmp_path):
    out = sweep.main(["--root", str(tmp_path), "--slurm", "--seeds", "0", "1", "--", "--total-steps", "1000"])
    text = (tmp_path / "sweep.sbatch").read_text()
    assert out["runs"] == 90 and "#SBATCH --array=0-89" in text
    assert "--seeds 0 1 --run-index \"$SLURM_ARRAY_TASK_ID\" -- --total-steps 1000" in text
    assert "# 89: " in text and "#SBATCH --gres=gpu:1" in text


def test_run_index_runs_one(tmp_path, monkeypatch):
    fake = FakeRunner()
    monkeypatch.setattr(sweep.subprocess, "run", fake)
    sweep.main(["--root", str(tmp_path), "--configs", "C5", "--seeds", "2", "--run-index", "4"])
    assert len(fake.calls) == 1 and "FrankaSweepInto-v0" in fake.calls[0][0]
    with pytest.raises(SystemExit):
        sweep.main(["--root", str(tmp_path), "--configs", "C5", "--seeds", "2", "--run-index", "5"])


class CodesRunner(FakeRunner):
    """Each run's process exits with the next code of ``codes``."""

    def __init__(self, codes):
        super().__init__()
        self.codes = list(codes)

    def __call__(self, cmd, stdout=None, stderr=None, env=None, cwd=None):
        super().__call__(cmd, stdout, stderr, env, cwd)
        return subprocess.CompletedProcess(cmd, self.codes.pop(0))


def test_early_stops_are_told_apart_from_failures(tmp_path, capsys):
    assert [sweep.stopped_early(c) for c in (None, 0, 3, 4, 130, 143, 1, 2, 137, -9)] == \
        [False, False, True, True, True, True, False, False, False, False]
    runs = sweep.grid(tasks=["FrankaOpenDrawer-v0"], configs=["C1", "C5"], seeds=[0])
    stopped = sweep.run_queue(runs, tmp_path / "a", [], jobs=1, gpus=[], runner=CodesRunner([0, 3]))
    assert "stopped early; run the sweep again to resume it" in capsys.readouterr().out
    assert sweep.sweep_exit_code(stopped) == 3
    failed = sweep.run_queue(runs, tmp_path / "b", [], jobs=1, gpus=[], runner=CodesRunner([143, 1]))
    assert sweep.sweep_exit_code(failed) == 1                 # a failure outranks an early stop
    assert sweep.sweep_exit_code(sweep.run_queue(runs, tmp_path / "c", [], jobs=1, gpus=[],
                                                 runner=CodesRunner([0, 0]))) == 0
    assert sweep.sweep_exit_code(["line"]) == 0 and sweep.sweep_exit_code({"sbatch": "x", "runs": 2}) == 0


def test_tag_names_a_variant_and_a_directory_of_another_run_is_refused(tmp_path):
    """--tag puts a variant's runs under names of their own; a directory whose config.json says
    another run (here: the grid's seed without the variant's flag, or with another labeller) is
    refused by the dry run, the single run and the group alike, never counted as done or resumed."""
    study = ["--oracle-like", "gemma-3-12b"]
    variant = study + ["--freeze-guard", "0.55"]
    sel = ["--root", str(tmp_path), "--tasks", "FrankaSoccer-v0", "--configs", "C5", "--seeds", "1", "2"]
    lines = sweep.main(sel + ["--dry-run", "--tag", "guard055", "--"] + variant)
    assert [f"--run-dir {tmp_path}/FrankaSoccer-v0-C5-guard055-s{s}" in line for s, line in zip((1, 2), lines)] == [True] * 2
    with pytest.raises(SystemExit, match="--tag"):
        sweep.main(sel + ["--dry-run", "--tag", "a/b"])
    # the grid's seed 1, finished, as rapid.py records it (an older run: no freeze-guard keys at all)
    r1 = sweep.Run("FrankaSoccer-v0", "C5", 1)
    cfg = vars(rapid.parse_args(sweep.command(r1, tmp_path, study)[2:]))
    for k in ("freeze_guard", "freeze_guard_rounds"):
        cfg.pop(k)
    d = sweep.run_dir(tmp_path, r1)
    d.mkdir()
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "summary.json").write_text(json.dumps({"complete": True}))
    assert sweep.main(sel + ["--dry-run", "--"] + study)[0].startswith("[done] ")
    for flags, what in ((variant, "freeze_guard: None there, 0.55 asked"), ([], "oracle_like: 'gemma-3-12b' there")):
        with pytest.raises(SystemExit, match=what):
            sweep.main(sel + ["--dry-run", "--"] + flags)
    ran = []

    def runner(cmd, **kw):
        ran.append(cmd)
        return subprocess.CompletedProcess(cmd, 0)
    with pytest.raises(SystemExit, match="holds another run"):
        sweep.execute(r1, tmp_path, variant, runner=runner)
    with pytest.raises(SystemExit, match="holds another run"):
        sweep.execute_group([r1, sweep.Run("FrankaSoccer-v0", "C5", 2)], tmp_path, variant, runner=runner)
    (d / "checkpoint.pt").write_bytes(b"x")                       # interrupted: not resumed with other flags
    (d / "summary.json").write_text(json.dumps({"complete": False}))
    with pytest.raises(SystemExit, match="holds another run"):
        sweep.execute(r1, tmp_path, variant, runner=runner)
    assert not ran
    # the variant under its tag runs beside it
    state, rc = sweep.execute(sweep.Run("FrankaSoccer-v0", "C5", 1, "guard055"), tmp_path, variant, runner=runner)
    assert (state, rc) == ("new", 0) and "FrankaSoccer-v0-C5-guard055-s1" in " ".join(ran[0])
