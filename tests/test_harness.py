"""The benchmark harness: t intervals, aggregation by hand, the grid, runners, cache, failures."""

import csv
import json
import math
import os

import pytest

from torchrl_salved.config import get_preset
from torchrl_salved.harness import (
    CellResult,
    aggregate,
    apply_overrides,
    config_hash,
    make_grid,
    parse_method,
    parse_seeds,
    run_benchmark,
    run_cells,
    t_interval,
    t_quantile,
)
from torchrl_salved.harness.cli import main
from torchrl_salved.harness.report import csv_rows, format_interval, markdown_report
from torchrl_salved.train.logging import _write_rows, read_metrics

T_975_2 = 4.302653  # t_{0.975, 2}, from tables
TINY = ["--set", "train.iterations=1", "--set", "train.figures=false"]


# -- Student t ---------------------------------------------------------------------------
@pytest.mark.parametrize("df, expected", [(1, 12.706205), (2, T_975_2), (4, 2.776445), (10, 2.228139), (30, 2.042272)])
def test_t_quantile_matches_tables(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=1e-6)
    assert t_quantile(0.025, df) == pytest.approx(-expected, abs=1e-6)


def test_t_quantile_rejects_bad_input():
    with pytest.raises(ValueError, match="p must be"):
        t_quantile(1.0, 3)
    with pytest.raises(ValueError, match="df must be"):
        t_quantile(0.975, 0)


def test_t_interval_by_hand():
    iv = t_interval([80.0, 90.0, 75.0])
    # mean 81.667; s^2 = (1.667^2 + 8.333^2 + 6.667^2) / 2 = 58.333; half = t * sqrt(58.333 / 3)
    assert iv.mean == pytest.approx(245.0 / 3)
    assert iv.std == pytest.approx(math.sqrt(175.0 / 3))
    assert iv.half_width == pytest.approx(T_975_2 * math.sqrt(175.0 / 9), rel=1e-6)
    assert iv.low == pytest.approx(245.0 / 3 - 18.972960, abs=1e-4)
    one = t_interval([5.0])
    assert one.mean == 5.0 and one.n == 1 and math.isnan(one.low) and math.isnan(one.high)
    assert math.isnan(t_interval([]).mean)
    with pytest.raises(ValueError, match="must be finite"):
        t_interval([1.0, float("nan")])


# -- aggregation on hand-made metric files -----------------------------------------------
SALVED_BASES = {0: 60.0, 1: 70.0, 2: 65.0}
SAVED_BASES = {0: 70.0, 1: 72.0, 2: 75.0}


def _write_metric_file(path, base, successes, violations, entered=()):
    """12 iterations, cost = base + 12 - i: mean over all base + 5.5, over the last 10 base + 4.5;
    the goal is reached on the successes and on iterations 1..9."""
    rows = [
        {
            "iteration": i,
            "cost": base + 12 - i,
            "success": float(i in successes),
            "reached": float(i in successes or i <= 9),
            "violation": float(i in violations),
            "entered_layout_difference": float(i in entered),
            "fallbacks": 0.0,
        }
        for i in range(1, 13)
    ]
    path.parent.mkdir(parents=True)
    _write_rows(path, rows)
    return path


def _hand_made_cells(tmp_path):
    cells = []
    for method, bases in (("salved", SALVED_BASES), ("saved", SAVED_BASES)):
        for seed, base in bases.items():
            # salved succeeds on 6 + 3*seed iterations, saved on 3; violations on seed iterations
            succ = set(range(1, 7 + 3 * seed)) if method == "salved" else {1, 2, 3}
            viol = set(range(1, seed + 1))
            entered = {1, 2, 3} if (method, seed) == ("salved", 1) else ()  # 3 of 12 in one seed
            path = _write_metric_file(tmp_path / f"{method}-{seed}" / "metrics.csv", base, succ, viol, entered)
            cells.append(
                CellResult("pointbot2", method, seed, f"{method}{seed}", str(path.parent), "ran", read_metrics(path))
            )
    return cells


def test_aggregate_gives_the_hand_computed_table(tmp_path):
    agg = aggregate(_hand_made_cells(tmp_path))
    salved = agg.summary("pointbot2", "salved")
    assert salved.seeds == [0, 1, 2] and salved.n_seeds == 3
    assert salved.per_seed["cost"] == [65.5, 75.5, 70.5]
    assert salved.per_seed["cost_last"] == [64.5, 74.5, 69.5]
    assert salved.per_seed["success"] == pytest.approx([6 / 12, 9 / 12, 12 / 12])
    assert salved.per_seed["violation"] == pytest.approx([0.0, 1 / 12, 2 / 12])
    assert salved.per_seed["reached"] == pytest.approx([9 / 12, 9 / 12, 12 / 12])
    assert salved.per_seed["entered_layout_difference"] == pytest.approx([0.0, 3 / 12, 0.0])
    # reached: 0.75, 0.75, 1.0 -> mean 5/6, s = sqrt(1/48), half = 4.302653 * s / sqrt(3) = 0.358554
    assert salved.intervals["reached"].mean == pytest.approx(5 / 6)
    assert salved.intervals["reached"].half_width == pytest.approx(0.358554, abs=1e-6)
    # cost over seeds: mean 70.5, s = 5 (deviations -5, 5, 0), half = 4.302653 * 5 / sqrt(3)
    iv = salved.intervals["cost"]
    assert iv.mean == pytest.approx(70.5)
    assert iv.std == pytest.approx(5.0)
    assert iv.half_width == pytest.approx(T_975_2 * 5.0 / math.sqrt(3.0), rel=1e-6)
    assert (iv.low, iv.high) == (pytest.approx(70.5 - 12.420689, abs=1e-5), pytest.approx(70.5 + 12.420689, abs=1e-5))
    assert salved.intervals["cost_last"].mean == pytest.approx(69.5)
    # success: 0.5, 0.75, 1.0 -> mean 0.75, s = 0.25, half = 4.302653 * 0.25 / sqrt(3) = 0.621034
    assert salved.intervals["success"].half_width == pytest.approx(0.621034, abs=1e-6)
    saved = agg.summary("pointbot2", "saved")
    assert saved.intervals["success"].mean == pytest.approx(0.25)
    assert saved.intervals["success"].std == 0.0 and saved.intervals["success"].half_width == 0.0
    # paired salved - saved: per-seed -10, -2, -10; mean -22/3, s^2 = 64/3, half = t * sqrt(64/9)
    (pair,) = agg.paired
    assert pair.seeds == [0, 1, 2]
    assert pair.diffs["cost"] == pytest.approx([-10.0, -2.0, -10.0])
    assert pair.intervals["cost"].mean == pytest.approx(-22.0 / 3)
    assert pair.intervals["cost"].half_width == pytest.approx(T_975_2 * 8.0 / 3.0, rel=1e-6)
    assert pair.diffs["cost_last"] == pytest.approx([-10.0, -2.0, -10.0])
    # rates, paired: success 6/12 - 3/12, 9/12 - 3/12, 12/12 - 3/12; reached 9/12 - 9/12 twice,
    # then 12/12 - 9/12; violations on the same iterations for both methods
    assert pair.diffs["success"] == pytest.approx([0.25, 0.5, 0.75])
    assert pair.diffs["reached"] == pytest.approx([0.0, 0.0, 0.25])
    assert pair.diffs["violation"] == pytest.approx([0.0, 0.0, 0.0])
    assert pair.intervals["success"].mean == pytest.approx(0.5)


def test_report_tables_show_the_hand_computed_numbers(tmp_path):
    agg = aggregate(_hand_made_cells(tmp_path))
    md = markdown_report(agg)
    assert (
        "| pointbot2 | salved | 3 | 70.5 [58.1, 82.9] | 69.5 [57.1, 81.9] | 0.75 [0.13, 1.37] | "
        "0.83 [0.47, 1.19] | 0.08 [-0.12, 0.29] |"
    ) in md
    # the layout difference: 0, 0.25, 0 -> mean 1/12, s = 0.144338, half = 0.358554
    assert "| pointbot2 | salved | 3 | 0.08 [-0.28, 0.44] | 1 of 3 |" in md
    assert "| pointbot2 | saved | 3 | 0.00 [0.00, 0.00] | 0 of 3 |" in md
    assert (
        "| pointbot2 | 3 | -7.3 [-18.8, 4.1] | -7.3 [-18.8, 4.1] | 0.50 [-0.12, 1.12] | 0.08 [-0.28, 0.44] "
        "| 0.00 [0.00, 0.00] |"
    ) in md
    assert "Student t" in md
    rows = {(r["kind"], r["method"], r["metric"]): r for r in csv_rows(agg)}
    assert rows["method", "saved", "cost"]["mean"] == pytest.approx(233.5 / 3)
    assert (
        rows["method", "saved", "reached"]["mean"] == pytest.approx(0.75)
        and rows["method", "saved", "reached"]["n_seeds"] == 3
    )
    assert rows["method", "salved", "entered_layout_difference"]["mean"] == pytest.approx(1 / 12)
    assert rows["paired", "salved-saved", "cost"]["ci_high"] == pytest.approx(-22 / 3 + T_975_2 * 8 / 3, rel=1e-6)


def test_one_seed_has_no_interval(tmp_path):
    cells = [c for c in _hand_made_cells(tmp_path) if c.seed == 0]
    agg = aggregate(cells)
    iv = agg.summary("pointbot2", "salved").intervals["cost"]
    assert iv.n == 1 and iv.mean == 65.5 and math.isnan(iv.half_width)
    assert format_interval(iv) == "65.5 (1 seed)"
    assert agg.paired[0].n_seeds == 1 and math.isnan(agg.paired[0].intervals["cost"].low)
    assert "65.5 (1 seed)" in markdown_report(agg)


# -- the grid ----------------------------------------------------------------------------
def test_seeds_count_or_list():
    assert parse_seeds("3") == [0, 1, 2]
    assert parse_seeds(2) == [0, 1]
    assert parse_seeds("4,9") == [4, 9]
    assert parse_seeds("7,") == [7]
    for bad in ("0", "-1,2", "1,1", "a"):
        with pytest.raises(ValueError, match="seeds"):
            parse_seeds(bad)


def test_grid_cells_and_hashes():
    cells = make_grid(
        "quick",
        tasks=["pointbot1", "pointbot3"],
        methods=["salved", "cem"],
        seeds=[0, 1],
        overrides=["train.iterations=4"],
    )
    assert len(cells) == 8
    assert [c.label() for c in cells[:3]] == ["pointbot1/salved/s0", "pointbot1/salved/s1", "pointbot1/cem/s0"]
    assert all(c.config.train.iterations == 4 and c.config.train.progress is False for c in cells)
    assert len({c.key for c in cells}) == 8
    again = make_grid("quick", tasks=["pointbot1"], methods=["salved"], seeds=[0], overrides=["train.iterations=4"])
    assert again[0].key == cells[0].key == config_hash(cells[0].config)


def test_grid_refuses_bad_input():
    with pytest.raises(ValueError, match="use --tasks"):
        make_grid("quick", overrides=["env.task=pointbot1"])
    with pytest.raises(ValueError, match="no field 'nope'"):
        make_grid("quick", overrides=["train.nope=1"])
    with pytest.raises(ValueError, match="expected an int"):
        apply_overrides(get_preset("quick"), ["train.iterations=abc"])
    with pytest.raises(ValueError, match="unknown methods"):
        make_grid("quick", methods=["ppo"])
    with pytest.raises(ValueError, match="unknown preset"):
        make_grid("huge")


def test_method_variants_parse_and_refuse_bad_input():
    assert parse_method("cem") == ("cem", ())
    assert parse_method(" saved:value.recipe=tuned, value.target_cap=100 ") == (
        "saved",
        ("value.recipe=tuned", "value.target_cap=100"),
    )
    for bad, match in (
        ("ppo:value.recipe=tuned", "unknown methods"),
        ("saved:", "give section.field=value"),
        ("saved:value.nope=1", "no field 'nope'"),
        ("saved:train.seed=3", "use --seeds"),
        ("saved:planner.horizon=5", "renamed planner.planning_horizon"),
    ):
        with pytest.raises(ValueError, match=match):
            parse_method(bad)


def test_grid_method_variant_is_its_own_cell_with_its_overrides():
    plain, tuned = make_grid("quick", tasks=["pointbot1"], methods=["saved", "saved:value.recipe=tuned"], seeds=[0])
    assert (plain.method, tuned.method) == ("saved", "saved:value.recipe=tuned")
    assert tuned.config.train.method == "saved" and tuned.label() == "pointbot1/saved:value.recipe=tuned/s0"
    assert (plain.config.value.recipe, tuned.config.value.recipe) == ("saved-rl", "tuned")
    # the variant's config is the plain config with its override, so the same key as --set gives
    (by_set,) = make_grid("quick", tasks=["pointbot1"], methods=["saved"], seeds=[0], overrides=["value.recipe=tuned"])
    assert tuned.key == by_set.key != plain.key
    with pytest.raises(
        ValueError, match="method 'saved:value.recipe=best': override 'value.recipe=best': ValueConfig: value"
    ):
        make_grid("quick", tasks=["pointbot1"], methods=["saved:value.recipe=best"], seeds=[0])
    with pytest.raises(ValueError, match="resolve to the same config"):
        make_grid("quick", tasks=["pointbot1"], methods=["saved", "saved:value.recipe=saved-rl"], seeds=[0])


def test_aggregate_pairs_salved_with_every_saved_variant(tmp_path):
    cells = _hand_made_cells(tmp_path)
    variant = "saved:value.recipe=tuned"
    for seed, base in {0: 50.0, 1: 80.0}.items():  # seeds 0 and 1 only
        path = _write_metric_file(tmp_path / f"tuned-{seed}" / "metrics.csv", base, {1}, ())
        cells.append(CellResult("pointbot2", variant, seed, f"t{seed}", str(path.parent), "ran", read_metrics(path)))
    agg = aggregate(cells)
    assert [(p.a, p.b) for p in agg.paired] == [("salved", "saved"), ("salved", variant)]
    other = agg.paired[1]
    # salved 65.5, 75.5 against 55.5, 85.5: +10, -10 on the two seeds both have
    assert other.seeds == [0, 1] and other.diffs["cost"] == pytest.approx([10.0, -10.0])
    md = markdown_report(agg)
    assert "## salved - saved, paired by seed" in md and f"## salved - {variant}, paired by seed" in md
    assert "| pointbot2 | 2 | 0.0 [-127.1, 127.1] | 0.0 [-127.1, 127.1] |" in md
    assert aggregate(cells, pairs=[(variant, "saved")]).paired[0].diffs["cost"] == pytest.approx([-20.0, 8.0])


def test_cli_joins_a_variant_split_at_its_commas(tmp_path, capsys):
    from torchrl_salved.harness.cli import _method_names

    assert _method_names(["salved,saved:value.recipe=tuned,value.target_cap=100", "cem"]) == [
        "salved",
        "saved:value.recipe=tuned,value.target_cap=100",
        "cem",
    ]
    with pytest.raises(SystemExit) as info:
        main(["--methods", "saved:value.nope=1", "--cache", str(tmp_path / "c"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1 and "no field 'nope'" in err[0]


def test_cli_usage_errors_exit_2(tmp_path, capsys):
    for argv in (
        ["--tasks", "pointbot9"],
        ["--set", "train.seed=3"],
        ["--seeds", "0"],
        ["--address", "x:1"],
        ["--set", "train.iterations=-1"],
    ):
        with pytest.raises(SystemExit) as info:
            main([*argv, "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")])
        assert info.value.code == 2
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "old,new",
    [
        ("planner.horizon", "planner.planning_horizon"),
        ("planner.iterations", "planner.optim_steps"),
        ("planner.elite_frac", "planner.top_k"),
        ("lyapunov.v", "lyapunov.margin_weight"),
    ],
)
def test_old_override_names_are_refused_naming_the_new_one(old, new, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["--set", f"{old}=3", "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert info.value.code == 2 and len(err) == 1 and err[0].startswith("salved-bench: error: ")
    assert f"{old} was renamed {new}" in err[0]


# -- runners, failures and the cache with an injected cell function ------------------------
def fake_cell(cell, cache_dir):
    """Three iterations with cost 50 + seed + i; raises for ``saved``."""
    if cell.method == "saved":
        raise RuntimeError(f"boom for {cell.label()}")
    rows = [{"iteration": i, "cost": 50.0 + cell.seed + i, "success": 1.0, "violation": 0.0} for i in (1, 2, 3)]
    return CellResult(cell.task, cell.method, cell.seed, cell.key, str(cache_dir / cell.key), "ran", rows)


def test_failed_cell_is_reported_and_the_others_finish(tmp_path):
    with pytest.warns(UserWarning, match="trajectories: skipping"):  # fake cells leave no checkpoint
        res = run_benchmark(
            "quick",
            ["pointbot1"],
            ["salved", "saved", "cem"],
            "2",
            out=tmp_path / "out",
            cache=tmp_path / "cache",
            runner="serial",
            cell_fn=fake_cell,
            verbose=False,
        )
    assert [r.status for r in res.results] == ["ran", "ran", "failed", "failed", "ran", "ran"]
    assert res.exit_code == 1
    failed = res.results[2]
    assert "RuntimeError: boom for pointbot1/saved/s0" in failed.error
    assert "RuntimeError: boom" in (tmp_path / "cache" / failed.key / "error.txt").read_text()
    assert [m.method for m in res.aggregate.methods] == ["salved", "cem"]
    assert res.aggregate.summary("pointbot1", "cem").per_seed["cost"] == [52.0, 53.0]
    assert res.aggregate.paired == []  # saved has no finished seed
    md = (tmp_path / "out" / "results.md").read_text()
    assert "## Failed cells" in md and "pointbot1/saved/s1" in md
    data = json.loads((tmp_path / "out" / "results.json").read_text())
    assert data["meta"]["statuses"] == {"ran": 4, "failed": 2}
    assert "boom for pointbot1/saved/s1" in data["aggregate"]["failed"][1]["error"]
    assert data["meta"]["machine"]["cpu_count"] == os.cpu_count()
    assert {"torch", "torchrl"} <= set(data["meta"]["versions"])
    assert data["meta"]["wall_time_s"] > 0
    with open(tmp_path / "out" / "results.csv", newline="") as fd:
        rows = list(csv.DictReader(fd))
    assert len(rows) == 2 * 5  # salved and cem, five metrics each (reached nan: the rows lack it)
    assert (tmp_path / "out" / "cost_curves.png").stat().st_size > 0


def test_run_cells_validates_runner(tmp_path):
    with pytest.raises(ValueError, match="runner must be one of"):
        run_cells([], tmp_path, runner="slurm")
    with pytest.raises(ValueError, match="workers must be"):
        run_cells([], tmp_path, workers=0)


# -- the real cell: train() on the quick preset ------------------------------------------
def _statuses(out):
    return [c["status"] for c in json.loads((out / "results.json").read_text())["cells"]]


def test_local_runner_end_to_end_then_cached(tmp_path):
    argv = [
        "--preset",
        "quick",
        "--tasks",
        "pointbot2",
        "--methods",
        "salved,saved",
        "--seeds",
        "1",
        *TINY,
        "--runner",
        "local",
        "--workers",
        "2",
        "--cache",
        str(tmp_path / "cache"),
        "--quiet",
    ]
    assert main([*argv, "--out", str(tmp_path / "first")]) == 0
    assert _statuses(tmp_path / "first") == ["ran", "ran"]
    md = (tmp_path / "first" / "results.md").read_text()
    assert "| pointbot2 | salved | 1 |" in md and "| pointbot2 | saved | 1 |" in md
    assert "| pointbot2 | 1 |" in md  # the paired table, one seed
    assert {"cost_curves.png", "trajectories.png"} <= {p.name for p in (tmp_path / "first").iterdir()}
    data = json.loads((tmp_path / "first" / "results.json").read_text())
    cell = data["cells"][0]
    assert len(cell["metrics"]) == 1 and 0 <= cell["metrics"][0]["cost"] <= 200
    ckpt = tmp_path / "cache" / cell["key"] / "checkpoint.pt"
    stamp = ckpt.stat().st_mtime_ns
    # second run: every cell is complete in the cache, so nothing is trained again
    assert main([*argv, "--out", str(tmp_path / "second")]) == 0
    assert _statuses(tmp_path / "second") == ["cached", "cached"]
    assert ckpt.stat().st_mtime_ns == stamp
    again = json.loads((tmp_path / "second" / "results.json").read_text())
    assert again["cells"][0]["metrics"] == cell["metrics"]


@pytest.fixture
def one_thread():
    """In-process cells with one torch thread, as the pool workers have (2 shared cores)."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def test_interrupted_cell_fails_then_resumes(tmp_path, monkeypatch, one_thread):
    from torchrl_salved.train import logging as run_logging

    write = run_logging.MetricsLog.write

    def crash(self, row):  # after the episode, before its checkpoint: the run stops at iteration 0
        raise RuntimeError(f"killed during iteration {row['iteration']}")

    kwargs = dict(
        preset="quick",
        tasks=["pointbot1"],
        methods=["cem"],
        seeds=[0],
        overrides=["train.iterations=1", "train.figures=false"],
        cache=tmp_path / "cache",
        runner="serial",
        figures=False,
        verbose=False,
    )
    monkeypatch.setattr(run_logging.MetricsLog, "write", crash)
    first = run_benchmark(out=tmp_path / "a", **kwargs)
    (failed,) = first.results
    assert first.exit_code == 1 and "RuntimeError: killed during iteration 1" in failed.error
    assert "killed during iteration 1" in (tmp_path / "cache" / failed.key / "error.txt").read_text()
    assert "killed during iteration 1" in (tmp_path / "a" / "results.md").read_text()
    monkeypatch.setattr(run_logging.MetricsLog, "write", write)
    second = run_benchmark(out=tmp_path / "b", **kwargs)
    (result,) = second.results
    assert second.exit_code == 0 and result.status == "resumed"
    assert [r["iteration"] for r in result.metrics] == [1]
    assert not (tmp_path / "cache" / result.key / "error.txt").exists()


def test_ray_runner_runs_the_same_grid(tmp_path):
    pytest.importorskip("ray", reason="the ray runner is optional (pip install 'torchrl_salved[ray]')")
    res = run_benchmark(
        "quick",
        ["pointbot1"],
        ["salved", "cem"],
        "1",
        ["train.iterations=1", "train.figures=false"],
        out=tmp_path / "out",
        cache=tmp_path / "cache",
        runner="ray",
        workers=2,
        figures=False,
        verbose=False,
    )
    assert res.exit_code == 0, [r.error for r in res.results]
    assert [r.status for r in res.results] == ["ran", "ran"]
    assert all(len(r.metrics) == 1 for r in res.results)


def test_cached_run_without_goal_metrics_gets_them_from_its_episodes(tmp_path, one_thread):
    """A cell logged before ``reached`` & co. existed: the cache fills them in from its states."""
    import torch

    from torchrl_salved.harness.cell import cached_result, run_cell

    (cell,) = make_grid(
        "quick",
        tasks=["pointbot3"],
        methods=["cem"],
        seeds=[0],
        overrides=["train.iterations=2", "train.figures=false", "train.progress=false"],
    )
    ran = run_cell(cell, tmp_path)
    keys = ("reached", "steps_to_goal", "goal_exits", "entered_layout_difference")
    assert all(key in row for row in ran.metrics for key in keys)
    ckpt = tmp_path / cell.key / "checkpoint.pt"
    state = torch.load(ckpt, weights_only=False)
    state["metrics"] = [{k: v for k, v in row.items() if k not in keys} for row in state["metrics"]]
    torch.save(state, ckpt)
    cached = cached_result(cell, tmp_path)
    assert json.dumps(cached.metrics, sort_keys=True) == json.dumps(ran.metrics, sort_keys=True)


# -- refusals before any cell, overrides of optional fields, error text ------------------
def test_optional_fields_can_be_overridden():
    cfg = apply_overrides(get_preset("quick"), ["lyapunov.lam=0.5", "lyapunov.anchor_weight=none"])
    assert cfg.lyapunov.lam == 0.5 and cfg.lyapunov.anchor_weight is None
    cells = make_grid(
        "quick", tasks=["pointbot1"], methods=["salved"], seeds=[0], overrides=["lyapunov.margin_weight=2"]
    )
    assert cells[0].config.lyapunov.margin_weight == 2.0
    with pytest.raises(ValueError, match="override lyapunov.lam: expected a float"):
        apply_overrides(get_preset("quick"), ["lyapunov.lam=abc"])
    with pytest.raises(ValueError, match="finite"):
        apply_overrides(get_preset("quick"), ["lyapunov.lam=inf"])


def test_an_unwritable_out_is_refused_before_the_first_cell(tmp_path):
    import subprocess
    import sys

    (tmp_path / "out").write_text("a file, not a folder")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torchrl_salved.harness",
            "--preset",
            "quick",
            "--tasks",
            "pointbot1",
            "--methods",
            "cem",
            "--seeds",
            "1",
            *TINY,
            "--set",
            "lyapunov.lam=0.5",
            "--out",
            str(tmp_path / "out"),
            "--cache",
            str(tmp_path / "cache"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("salved-bench: error: --out") and str(tmp_path / "out") in lines[0]
    assert not (tmp_path / "cache").exists()  # no cell ran


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="needs a user a read-only folder stops")
def test_a_read_only_out_is_refused_before_the_first_cell(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out").chmod(0o500)
    try:
        with pytest.raises(SystemExit) as info:
            main(
                [
                    "--preset",
                    "quick",
                    "--tasks",
                    "pointbot1",
                    "--methods",
                    "cem",
                    "--seeds",
                    "1",
                    *TINY,
                    "--out",
                    str(tmp_path / "out"),
                    "--cache",
                    str(tmp_path / "cache"),
                ]
            )
    finally:
        (tmp_path / "out").chmod(0o700)
    assert info.value.code == 2 and "--out" in capsys.readouterr().err
    assert not (tmp_path / "cache").exists()


def test_help_says_95_percent(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "95% Student t" in " ".join(out.split()) and "%%" not in out


def test_a_failure_to_write_error_txt_keeps_the_real_error_last(tmp_path):
    from torchrl_salved.harness import execute_cell

    cell = make_grid("quick", tasks=["pointbot1"], methods=["cem"], seeds=[0])[0]
    (tmp_path / cell.key).write_text("a file where the cell folder should be")

    def boom(cell, cache_dir):
        raise RuntimeError("the real error")

    result = execute_cell(boom, cell, tmp_path)
    assert result.error.strip().splitlines()[-1] == "RuntimeError: the real error"
    assert "could not write" in result.error
    agg = aggregate([result])
    assert "RuntimeError: the real error" in markdown_report(agg)
