"""The scripts in ``examples/``: each one's smoke run, its returned metrics and its command line (STYLE §11, §13)."""

import ast
import dataclasses
import importlib
import importlib.util
import json
import pathlib
import sys

import pytest
import torch

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"
NAMES = ["drop_in_planner", "oracle_planning", "lyapunov_value", "salved_pointbot", "own_task"]


def load(name: str):
    """Import ``examples/<name>.py`` as a module (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _one_thread_and_private_rng():
    """One CPU thread (the examples set it too), and the global RNG left as it was found."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with torch.random.fork_rng(devices=[]):
        yield
    torch.set_num_threads(threads)


def run(module, args, capsys) -> dict:
    """``module.main(args)``; checks that the last printed line is the returned metrics as JSON."""
    metrics = module.main(args)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == json.loads(json.dumps(metrics).replace("NaN", "null"))
    return metrics


def is_png(path) -> bool:
    return pathlib.Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- what the examples import -------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_examples_import_only_the_public_api(name):
    """STYLE §13: names from the packages' ``__all__``, no sibling helper module."""
    tree = ast.parse((EXAMPLES / f"{name}.py").read_text())
    siblings = {path.stem for path in EXAMPLES.glob("*.py")}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            assert not {alias.name.split(".")[0] for alias in node.names} & siblings
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0 and node.module.split(".")[0] not in siblings, node.module
            if node.module.startswith("torchrl_salved"):
                public = importlib.import_module(node.module).__all__
                assert all(alias.name in public for alias in node.names), (node.module, public)


# -- command lines ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_command_line_defaults_smoke_and_overrides(name, capsys):
    module = load(name)
    assert module.parse_args([]) == module.Args()
    assert module.parse_args(["--smoke"]) == module.SMOKE
    assert module.SMOKE != module.Args()  # --smoke does shrink something
    first = dataclasses.fields(module.Args)[0]  # an explicit flag wins over the smoke preset
    value = getattr(module.SMOKE, first.name) + 1
    assert getattr(module.parse_args(["--smoke", f"--{first.name}", str(value)]), first.name) == value
    with pytest.raises(SystemExit):
        module.parse_args(["--help"])
    assert "--smoke" in capsys.readouterr().out  # the help renders (field docstrings as help)


# -- drop_in_planner --------------------------------------------------------------------------
def test_drop_in_planner_value_reaches_goal_and_constraint_keeps_the_speed_limit(capsys):
    module = load("drop_in_planner")
    args = module.SMOKE
    m = run(module, args, capsys)
    # a 1 s horizon sees no reward from 3 units away: both plain planners never reach the goal
    for name in ("cem", "safe_cem"):
        assert not m[name]["reached_goal"] and m[name]["return"] == -args.steps
    # the terminal value brings the cart in, and speeds past the limit on the way
    assert m["safe_cem_value"]["reached_goal"]
    assert m["safe_cem_value"]["violations"] > 0 and m["safe_cem_value"]["max_speed"] > args.speed_limit
    # the chance constraint removes every violation and still reaches the goal
    constrained = m["safe_cem_value_constraint"]
    assert constrained["reached_goal"] and constrained["violations"] == 0
    assert constrained["max_speed"] <= args.speed_limit
    assert constrained["return"] > m["cem"]["return"]
    assert all(row["plan_ms_per_step"] > 0 for row in m.values())


# -- oracle_planning --------------------------------------------------------------------------
def test_oracle_planning_reaches_the_goal_without_violation_and_saves_a_png(tmp_path, capsys):
    module = load("oracle_planning")
    out = tmp_path / "oracle.png"
    m = run(module, dataclasses.replace(module.SMOKE, out=str(out)), capsys)
    assert m["layout"] == 3 and not m["violation"]
    assert m["success"] and m["first_step_in_goal"] is not None
    assert m["final_distance"] <= 1.0 < m["start_distance"]
    # iteration cost = steps outside the goal (no obstacle step): at least the first arrival
    assert m["first_step_in_goal"] <= m["cost"] <= module.SMOKE.steps
    assert m["figure"] == str(out) and is_png(out)


def test_plots_are_skipped_with_a_note_without_matplotlib(monkeypatch, tmp_path, capsys):
    import torchrl_salved.envs.render as render

    def missing():
        raise ImportError("figures need matplotlib")

    monkeypatch.setattr(render, "require_matplotlib", missing)
    oracle = load("oracle_planning")
    out = tmp_path / "none.png"
    assert oracle.plot_episode(str(out), 2, torch.zeros(3, 4), torch.zeros(2, 5, 4)) is None
    assert "no figure" in capsys.readouterr().out and not out.exists()
    lyap = load("lyapunov_value")
    xs = torch.linspace(-1, 1, 3)
    assert lyap.plot_value(str(out), 2, xs, xs, torch.ones(3, 3), 0.5, torch.zeros(1, 2, 2)) is None
    assert not out.exists()


# -- lyapunov_value ---------------------------------------------------------------------------
def test_lyapunov_value_fit_is_finite_zero_at_goal_and_above_its_floor(tmp_path, capsys):
    module = load("lyapunov_value")
    out = tmp_path / "v.png"
    m = run(module, dataclasses.replace(module.SMOKE, out=str(out)), capsys)
    assert m["finite"] and not m["diverged"] and m["epochs"] == module.SMOKE.epochs
    assert m["num_pairs"] == module.SMOKE.num_demos * 100
    assert m["v_goal"] == 0.0  # V(goal) = 0 by construction
    assert m["v_far"] >= m["v_floor_far"] > 0  # V(x) >= s_v l_l ||x||^2
    assert 0.0 <= m["decrease_cost"] <= 1.0 and m["l_s"] == m["l_s"]  # a fraction; l_s not NaN
    assert 0.0 <= m["demo_states_in_level_set"] <= 1.0
    assert m["figure"] == str(out) and is_png(out)


# -- salved_pointbot --------------------------------------------------------------------------
def test_salved_pointbot_runs_its_iterations_and_grows_the_safe_set(capsys):
    module = load("salved_pointbot")
    args = module.SMOKE
    m = run(module, args, capsys)
    rows = m["iterations"]
    assert [r["iteration"] for r in rows] == list(range(1, args.iterations + 1))
    # the safe set holds every demo state (T + 1 per demo), then each successful episode's
    demo_states = args.num_demos * 101
    assert m["first_fit"]["safe_states"] == demo_states and m["first_fit"]["value_finite"]
    successes = 0
    for row in rows:
        successes += row["success"]
        assert row["safe_states"] == demo_states + 101 * successes
        assert 0 <= row["cost"] <= 200 and isinstance(row["violation"], bool)
        assert row["value_finite"] and 0 <= row["fallbacks"] <= 100
    assert m["mean_cost"] == pytest.approx(sum(r["cost"] for r in rows) / len(rows))
    assert 70.0 < m["demo_cost"] < 90.0  # SPEC §2: about 78 on layout 2


# -- own_task -----------------------------------------------------------------------------------
def test_own_task_trains_salved_on_a_users_gymnasium_env(tmp_path, capsys):
    module = load("own_task")
    m = run(module, dataclasses.replace(module.SMOKE, logdir=str(tmp_path)), capsys)
    assert m["task"] == "cart" and m["iterations"] == module.SMOKE.iterations
    assert all(0 <= c <= 40 for c in m["costs"]) and 0 <= m["success_rate"] <= 1
    assert 0 < m["demo_cost"] < 40  # the teacher's demos end in the goal
    run_dir = pathlib.Path(m["run_dir"])
    assert run_dir.parent == tmp_path and json.loads((run_dir / "config.json").read_text())["env"]["task"] == "cart"
