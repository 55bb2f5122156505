"""The experiment runner (bayes_policy_search.experiment) and the report (…report)."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.runner import (
    current_configs,
    experiment_status,
    resolve_config,
    run_experiment,
    setting_defaults,
)
from bayes_policy_search.experiment import ExperimentMismatchError, list_specs, load_spec
from bayes_policy_search.report import (
    changed_settings,
    collect_rows,
    kept_incumbent_changes,
    load_comparisons,
    markdown_sections,
    write_figures,
)
from bayes_policy_search.report_regions import render_regions, stale_regions
from bayes_policy_search.rows import ROW_SCHEMA, git_state, reach_stays, read_rows

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "experiments"


# ------------------------------------------------------------------------ the reach/stays rule
@pytest.mark.parametrize(
    ("curve", "reach_by", "stays_through", "expected"),
    [
        ([-900, -800, -700], 3, 3, (None, False, False)),  # never reached
        ([-900, -800, -700, -150], 3, 4, (4, False, False)),  # reached, but late
        ([-900, -150, -100, -120], 3, 4, (2, True, True)),  # reached and stays
        ([-900, -150, -250, -100], 3, 4, (2, True, False)),  # dips after reaching
        ([-900, -150, -100, -250], 3, 3, (2, True, True)),  # the dip is past stays_through
        ([-900, -200.0, -200.0], 2, 3, (2, True, True)),  # exactly at the threshold counts
        ([-900, -200.1], 2, 2, (None, False, False)),  # just below does not
        ([-100, -900], 1, 1, (1, True, True)),  # episode 1 (the random one) counts
        ([-100, -900], 1, 2, (1, True, False)),
        ([-900, -100, -900], None, None, (2, True, False)),  # no limits: the whole curve
        ([None, -150, None, -100], 2, 4, (2, True, True)),  # None: not evaluated, skipped
        ([-150, math.nan], 1, 2, (1, True, False)),  # NaN is never at the threshold
    ],
)
def test_reach_stays(curve, reach_by, stays_through, expected):
    assert reach_stays(curve, -200.0, reach_by, stays_through) == expected


def test_reach_stays_sparse_mapping_and_bad_input():
    # DDPG-style evaluations every 5 episodes: episode -> return
    assert reach_stays({5: -300.0, 10: -150.0}, -200, 10, 10) == (10, True, True)
    assert reach_stays({10: -150.0, 5: -300.0}, -200, 5, 10) == (10, False, False)
    assert reach_stays({}, -200, 3, 3) == (None, False, False)
    with pytest.raises(ValueError, match="reach_by"):
        reach_stays([0.0], 0.0, 3, 2)
    with pytest.raises(ValueError, match="threshold"):
        reach_stays([0.0], math.nan)
    with pytest.raises(ValueError, match="numbered from 1"):
        reach_stays({0: 1.0}, 0.0)


# -------------------------------------------------------------------------------- spec files
def _spec_file(tmp_path: Path, text: str, name: str = "exp") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


BASE = 'agent = "bps"\nenv = "Pendulum-v1"\nseeds = [0]\nepisodes = 2\n'


def _one_line_error(excinfo: pytest.ExceptionInfo) -> str:
    text = str(excinfo.value)
    assert "\n" not in text
    return text


def test_spec_loading_and_one_line_errors(tmp_path):
    spec = load_spec(_spec_file(tmp_path, BASE + "threshold = -200\nreach_by = 1\n"))
    assert spec.name == "exp" and spec.seeds == (0,) and spec.criteria == (-200.0, 1, 2)
    with pytest.raises(FileNotFoundError) as e:
        load_spec(tmp_path / "nope.toml")
    assert "nope.toml" in _one_line_error(e)
    cases = [
        (BASE + "foo = 1\n", "unknown key 'foo'"),
        (BASE.replace("episodes = 2", 'episodes = "two"'), "episodes must be an integer"),
        (BASE.replace("seeds = [0]", "seeds = [0, 0]"), "repeat"),
        (BASE + "reach_by = 1\n", "needs a threshold"),
        (BASE + "threshold = 1\nreach_by = 3\n", "reach_by must be an integer in"),
        (BASE.replace('"bps"', '"ppo"'), "agent must be one of"),
        (BASE + "[overrides]\nepisodes = 3\n", "top level"),
        (BASE + "seeds = [1]\n", "not valid TOML"),
        ('agent = "bps"\nseeds = [0]\nepisodes = 2\n', "missing key 'env'"),
    ]
    for text, message in cases:
        with pytest.raises(ValueError) as e:
            load_spec(_spec_file(tmp_path, text))
        assert message in _one_line_error(e), text


def test_rows_record_the_episode_check_as_the_steps_it_runs(tmp_path):
    # Pendulum's thesis setting incumbent_horizon="episode" is its 200 steps, over the
    # action repeat a spec sets; a number in the overrides stays as given
    for extra, steps in (("", 200), ("action_repeat = 2\n", 100), ("incumbent_horizon = 7\n", 7)):
        spec = load_spec(_spec_file(tmp_path, BASE + "[overrides]\n" + extra))
        config, resolved = resolve_config(spec)
        assert config.incumbent_horizon == steps and resolved["incumbent_horizon"] == steps


def test_a_spec_without_the_incumbent_check_drops_the_tasks_settings_of_it(tmp_path):
    spec = load_spec(_spec_file(tmp_path, BASE + "[overrides]\nkeep_incumbent = false\n"))
    config, resolved = resolve_config(spec)  # Pendulum's incumbent_margin = 2 goes with it
    assert not config.keep_incumbent and resolved["incumbent_margin"] == 0.0


def test_override_merge_and_errors(tmp_path):
    spec = load_spec(
        _spec_file(
            tmp_path,
            BASE + '[overrides]\nhidden = [4, 4]\nincumbent_horizon = "none"\n'
            "[overrides.cmaes]\npopsize = 5\n[overrides.reward_prior]\nprior_std = 50\n",
        )
    )
    config, resolved = resolve_config(spec)
    assert config.hidden == (4, 4) and config.incumbent_horizon is None
    assert config.episodes == 2 and config.cmaes.popsize == 5
    assert config.cmaes.generations == 180  # Pendulum's own, kept: merged key-wise
    assert config.reward_prior.prior_std == 50.0 and config.reward_prior.noise_std == 1.0
    assert resolved["hidden"] == [4, 4] and json.loads(json.dumps(resolved)) == resolved
    cases = [
        ("horizn = 3\n", "unknown config key 'horizn'"),
        ("[cmaes]\npopsiz = 3\n", "unknown config key 'cmaes.popsiz'"),
        ('belief_tracking = "no"\n', "'belief_tracking' must be a boolean"),
        ("horizon = 2.5\n", "'horizon' must be an integer"),
        ("horizon = 0\n", "horizon must be an integer >= 1"),  # the config's own check
        ('hidden = [4, "a"]\n', "'hidden' must be a list"),
    ]
    for text, message in cases:
        text = text.replace("[cmaes]", "[overrides.cmaes]")
        body = BASE + ("" if text.startswith("[") else "[overrides]\n") + text
        with pytest.raises(ValueError) as e:
            resolve_config(load_spec(_spec_file(tmp_path, body)))
        assert message in _one_line_error(e), text


def test_repo_experiments_load_and_resolve():
    specs = {s.name: s for s in list_specs(EXPERIMENTS)}
    for name in ("smoke", "pendulum_defaults", "mountaincar_defaults", "pendulum_ddpg"):
        assert name in specs
    for spec in specs.values():
        _, resolved = resolve_config(spec)
        if spec.agent == "bps":
            assert resolved["episodes"] == spec.episodes and resolved["env_id"] == spec.env
    assert resolve_config(specs["pendulum_no_tracking"])[1]["belief_tracking"] is False
    assert resolve_config(specs["pendulum_ddpg"])[1]["eval_every"] == 1
    for kind in ("pilco", "deep_pilco"):
        config, resolved = resolve_config(specs[f"pendulum_{kind}"])
        assert config.episodes == resolved["episodes"] == specs[f"pendulum_{kind}"].episodes


@pytest.mark.parametrize("kind", ["pilco", "deep_pilco"])
def test_pilco_kinds_run_one_seed(tmp_path, kind):
    """The PILCO agents run through the runner: overrides reach the agent, rows hold the
    per-episode evaluations on the env's own reward."""
    from agents.runner import run_seed

    model = (
        "gp_iterations = 2\npolicy_iterations = 1\n"
        if kind == "pilco"
        else "model_steps = 2\npolicy_steps = 1\nhidden = [8]\n"
    )
    body = (
        f'agent = "{kind}"\nenv = "Pendulum-v1"\nseeds = [0]\nepisodes = 2\n[overrides]\n'
        "horizon = 5\neval_episodes = 1\nmax_episode_steps = 10\n" + model
    )
    spec = load_spec(_spec_file(tmp_path, body))
    row = run_seed(spec, 0)
    assert row["agent"] == kind and row["config"]["horizon"] == 5
    assert [h["episode"] for h in row["history"]] == [1, 2]
    assert [h["steps"] for h in row["history"]] == [10, 10]
    assert all(np.isfinite(h["eval/mean_return"]) for h in row["history"])


# ------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def smoke_results(tmp_path_factory):
    """The smoke experiment run once, 1 worker process, into a temporary results dir."""
    results = tmp_path_factory.mktemp("results")
    spec = load_spec(EXPERIMENTS / "smoke.toml")
    seen = []
    rows = run_experiment(spec, results, workers=1, on_row=lambda r, reused: seen.append(reused))
    return spec, results, rows, seen


def test_smoke_end_to_end_rows(smoke_results):
    spec, results, rows, seen = smoke_results
    assert seen == [False, False]
    assert [r["seed"] for r in rows] == [0, 1]
    commit, _ = git_state()
    _, resolved = resolve_config(spec)
    for row in rows:
        assert row["schema"] == ROW_SCHEMA and row["experiment"] == "smoke"
        assert row["commit"] == commit and isinstance(row["dirty"], bool)
        assert row["config"] == resolved and row["torch_threads"] == 1
        assert set(row["versions"]) >= {"torch", "numpy", "cma", "gymnasium"}
        assert set(row["cpu"]) == {"model", "count", "isa"} and row["cpu"]["model"]
        assert row["cpu"]["count"] == os.cpu_count() and isinstance(row["cpu"]["isa"], list)
        assert row["wall_s"] > 0
        assert [h["episode"] for h in row["history"]] == [1, 2]
        assert all("eval/mean_return" in h and "return" in h for h in row["history"])
        assert "rollout/imagined_return_H" in row["history"][1]
        assert any(k.startswith("cmaes/") for k in row["history"][1])
    assert read_rows(results / "smoke.jsonl") == rows


def test_resume_skips_done_seeds(smoke_results):
    spec, results, rows, _ = smoke_results
    seen = []
    again = run_experiment(spec, results, workers=1, on_row=lambda r, reused: seen.append(reused))
    assert seen == [True, True] and again == rows
    assert len(read_rows(results / "smoke.jsonl")) == 2
    states = experiment_status(spec, results)
    assert [s["state"] for s in states] == ["done", "done"]


def test_other_commit_refused_unless_rerun(smoke_results, tmp_path):
    spec, results, rows, _ = smoke_results
    path = tmp_path / "smoke.jsonl"
    shutil.copy(results / "smoke.jsonl", path)
    old = [dict(rows[0]), {**rows[1], "commit": "0123456789abcdef0123456789abcdef01234567"}]
    path.write_text("".join(json.dumps(r) + "\n" for r in old))
    with pytest.raises(ExperimentMismatchError) as e:
        run_experiment(spec, tmp_path, workers=1)
    assert "commit 0123456789ab" in _one_line_error(e) and "--rerun" in str(e.value)
    assert [s["state"] for s in experiment_status(spec, tmp_path)] == ["done", "stale"]
    # another config at the same commit is refused too
    path.write_text(json.dumps({**rows[0], "config_sha": "x"}) + "\n")
    with pytest.raises(ExperimentMismatchError, match="another config"):
        run_experiment(spec, tmp_path, seeds=[0], workers=1)
    # --rerun moves the old rows aside (seed 0 only: nothing left to train)
    path.write_text("".join(json.dumps(r) + "\n" for r in old))
    kept = run_experiment(spec, tmp_path, seeds=[0], workers=1, rerun=True)
    assert kept == [rows[0]] and read_rows(path) == [rows[0]]
    assert read_rows(tmp_path / "smoke.0123456789ab.jsonl") == [old[1]]


def test_a_second_run_of_one_experiment_is_refused_and_duplicates_are_not_counted(
    smoke_results, tmp_path
):
    import fcntl

    spec, results, rows, _ = smoke_results
    shutil.copy(results / "smoke.jsonl", tmp_path / "smoke.jsonl")
    with (tmp_path / ".smoke.lock").open("w") as held:  # another run holds the lock
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(ExperimentMismatchError, match="another run of experiment 'smoke'"):
            run_experiment(spec, tmp_path, workers=1)
    assert run_experiment(spec, tmp_path, workers=1) == rows  # released: runs (reuses) again
    # two runs that did write the same seed twice: the report refuses to count both
    (tmp_path / "smoke.jsonl").write_text("".join(json.dumps(r) + "\n" for r in [*rows, rows[1]]))
    with pytest.raises(ValueError, match=r"more than one row of seed\(s\) \[1\]"):
        collect_rows(tmp_path)


def test_cli_status_and_bad_workers(smoke_results):
    _, results, _, _ = smoke_results
    cli = [sys.executable, str(ROOT / "scripts" / "experiment.py"), "--results", str(results)]
    out = subprocess.run([*cli, "status", "smoke"], capture_output=True, text=True, check=True)
    assert "2 / 2 seeds done" in out.stdout
    bad = subprocess.run([*cli, "run", "smoke", "--workers", "999"], capture_output=True, text=True)
    assert bad.returncode == 1 and bad.stderr.count("\n") == 1 and "workers" in bad.stderr


# ------------------------------------------------------------------------------------ report
def test_report_regions_check_and_write(smoke_results, tmp_path):
    _, results, _, _ = smoke_results
    by_name, _ = collect_rows(results)
    sections = markdown_sections(by_name, EXPERIMENTS)
    assert set(sections) == {"smoke", "summary", "all_experiments"}
    assert "| seed | 1 | 2 | first >= -1500.0 | reach | stays | wall (s) |" in sections["smoke"]
    assert "| smoke | bps | Pendulum-v1 | 2 | 2 |" in sections["all_experiments"]
    # the headline table holds the experiments comparisons/summary.toml names: not smoke
    assert "| smoke |" not in sections["summary"]
    md = tmp_path / "README.md"
    md.write_text(
        "# Title\n\n<!-- report:smoke -->\nold\n<!-- /report:smoke -->\n\ntext\n\n"
        "<!-- report:summary --><!-- /report:summary -->\n"
    )
    assert stale_regions(md.read_text(), sections) == ["smoke", "summary"]
    fresh = render_regions(md.read_text(), sections)
    assert fresh.startswith("# Title\n\n<!-- report:smoke -->\n**smoke**") and "\ntext\n" in fresh
    assert stale_regions(fresh, sections) == [] and render_regions(fresh, sections) == fresh
    with pytest.raises(ValueError, match="no experiment with rows"):
        render_regions("<!-- report:nope -->\n<!-- /report:nope -->", sections)
    with pytest.raises(ValueError, match="no matching"):
        stale_regions("<!-- report:smoke -->\n", sections)

    cli = [sys.executable, str(ROOT / "scripts" / "report.py"), "--results", str(results)]
    cli += ["--experiments", str(EXPERIMENTS), "--docs", str(tmp_path / "docs")]
    check = subprocess.run([*cli, "--check", str(md)], capture_output=True, text=True)
    assert check.returncode == 1 and check.stderr.count("\n") == 1 and "smoke" in check.stderr
    subprocess.run([*cli, "--write", str(md), "--no-figures"], check=True, capture_output=True)
    assert md.read_text() == fresh
    check = subprocess.run([*cli, "--check", str(md)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    md.write_text(fresh.replace("| 0 |", "| 0 | 1 |", 1))  # a changed table is detected
    assert subprocess.run([*cli, "--check", str(md)], capture_output=True).returncode == 1


def _with_comparison(tmp_path, text: str) -> Path:
    """A copy of the repo's experiments with one comparison file, ``comparisons/pair.toml``."""
    folder = tmp_path / "experiments"
    (folder / "comparisons").mkdir(parents=True)
    shutil.copy(EXPERIMENTS / "smoke.toml", folder / "smoke.toml")
    (folder / "comparisons" / "pair.toml").write_text(text)
    return folder


def test_report_figures(smoke_results, tmp_path):
    _, _, rows, _ = smoke_results
    by_name = {"smoke": rows, "smoke_copy": [{**r, "experiment": "smoke_copy"} for r in rows]}
    experiments = _with_comparison(
        tmp_path, 'title = "Smoke twice"\nexperiments = ["smoke", "smoke_copy", "absent"]\n'
    )
    (experiments / "comparisons" / "summary.toml").write_text('experiments = ["smoke"]\n')
    paths = write_figures(by_name, tmp_path / "docs", experiments)
    names = sorted(p.name for p in paths)
    assert names == ["curve_smoke.png", "curve_smoke_copy.png", "fig_pair.png"]  # no summary
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)


def test_report_comparison_section(smoke_results, tmp_path):
    _, _, rows, _ = smoke_results
    copy = [{**r, "experiment": "smoke_copy", "wall_s": 7.0} for r in rows]
    experiments = _with_comparison(
        tmp_path, 'title = "Smoke twice"\nexperiments = ["smoke", "smoke_copy", "absent"]\n'
    )
    sections = markdown_sections({"smoke": rows, "smoke_copy": copy}, experiments)
    text = sections["pair"]
    assert text.startswith("**Smoke twice** (figure `fig_pair.png`)")
    assert "| experiment | agent | seeds | 1 | 2 | reach | stays | median wall (s) |" in text
    med = [_median_eval(rows, e) for e in (1, 2)]
    assert f"| smoke_copy | bps | 2 | {med[0]} | {med[1]} |" in text and "| 7 |" in text
    assert text.endswith("Not run yet: absent.")
    # a comparison none of whose experiments has rows has no section
    assert "pair" not in markdown_sections({}, experiments)
    # comparisons/summary.toml picks the headline table's experiments, in its order
    (experiments / "comparisons" / "summary.toml").write_text(
        'experiments = ["smoke_copy", "absent", "smoke"]\n'
    )
    sections = markdown_sections({"smoke": rows, "smoke_copy": copy}, experiments)
    lines = [line.split(" | ")[0] for line in sections["summary"].splitlines()[2:]]
    assert lines == ["| smoke_copy", "| smoke"]
    assert sections["all_experiments"].splitlines()[2].startswith("| smoke |")
    (experiments / "comparisons" / "summary.toml").unlink()
    for bad, message in [
        ('experiments = "smoke"\n', "non-empty list"),
        ('experiments = ["smoke"]\ntitel = "x"\n', "unknown key(s) ['titel']"),
        ("experiments = [\n", "not valid TOML"),
    ]:
        (experiments / "comparisons" / "pair.toml").write_text(bad)
        with pytest.raises(ValueError, match=re.escape(message)):
            load_comparisons(experiments)


def test_kept_incumbent_table(smoke_results, tmp_path):
    """Kept incumbents: the evaluation change from the episode before, against a hand count."""

    def row(evals, kept):
        history = [{"episode": i + 1, "eval/mean_return": v} for i, v in enumerate(evals)]
        for entry, k in zip(history, kept):
            if k is not None:
                entry["cmaes/kept_incumbent"] = k
        return {"history": history}

    rows = [
        row([-900.0, -300.0, -300.0, -420.0], [None, None, 1.0, 1.0]),  # 0, then -120
        row([-900.0, -150.0, -140.0, -140.0], [None, None, 0.0, 1.0]),  # 0
    ]
    assert kept_incumbent_changes(rows) == [0.0, -120.0, 0.0]
    _, _, smoke, _ = smoke_results
    experiments = _with_comparison(
        tmp_path, 'title = "Kept"\nexperiments = ["smoke", "fake"]\nkept_incumbents = true\n'
    )
    fake = [{**smoke[0], "experiment": "fake", **r} for r in rows]
    text = markdown_sections({"smoke": smoke, "fake": fake}, experiments)["pair"]
    assert "| fake | 3 | 2 | 0.0 | -120.0 |" in text
    assert "| experiment | kept | unchanged | median change | largest fall |" in text
    (experiments / "comparisons" / "pair.toml").write_text(
        'experiments = ["smoke"]\nkept_incumbents = 1\n'
    )
    with pytest.raises(ValueError, match="kept_incumbents must be true or false"):
        load_comparisons(experiments)


def _median_eval(rows, episode: int) -> str:
    values = sorted(r["history"][episode - 1]["eval/mean_return"] for r in rows)
    return f"{sum(values) / len(values):.1f}"  # two seeds: the median is the mean


# --------------------------------------------------------------------------------------- ray
def test_ray_backend(tmp_path):
    ray = pytest.importorskip("ray")
    spec = load_spec(EXPERIMENTS / "smoke.toml")
    ray.init(num_cpus=1, include_dashboard=False, logging_level="ERROR")
    try:
        rows = run_experiment(spec, tmp_path, seeds=[1], backend="ray")
    finally:
        ray.shutdown()
    assert [r["seed"] for r in rows] == [1] and rows[0]["torch_threads"] == 1
    assert read_rows(tmp_path / "smoke.jsonl") == rows


def test_readme_and_results_tables_equal_what_the_rows_generate():
    """The generated regions of README.md and docs/results.md cannot drift from results/."""
    by_name, _ = collect_rows(ROOT / "results")
    sections = markdown_sections(
        by_name, EXPERIMENTS, current_configs(EXPERIMENTS), setting_defaults(EXPERIMENTS)
    )
    for md in (ROOT / "README.md", ROOT / "docs" / "results.md"):
        text = md.read_text()
        assert "<!-- report:" in text, md
        assert stale_regions(text, sections, str(md)) == [], f"run scripts/report.py --write {md}"


def test_the_summary_marks_rows_of_a_setting_that_has_changed_since(smoke_results):
    _, _, rows, _ = smoke_results
    spec = load_spec(EXPERIMENTS / "smoke.toml")
    today = resolve_config(spec)[1]
    assert all(changed_settings(r, today) == [] for r in rows)
    older = [{**r, "config": {**r["config"], "cmaes": {**r["config"]["cmaes"]}}} for r in rows]
    older[0]["config"]["cmaes"]["popsize"] = today["cmaes"]["popsize"] + 1  # a default since
    older[1]["config"]["horizon"] = today["horizon"] + 1
    del older[1]["config"]["gamma"]  # a setting added since: its default keeps the old runs
    assert changed_settings(older[0], today) == ["cmaes.popsize"]
    assert changed_settings(older[1], today) == ["horizon"]
    # a setting added since whose value today is not its default: the old rows ran without it
    defaults = setting_defaults(EXPERIMENTS)["smoke"]
    assert defaults["gamma"] == today["gamma"]
    assert changed_settings(older[1], today, defaults) == ["horizon"]
    older_tol = {**rows[0], "config": {k: v for k, v in rows[0]["config"].items()}}
    del older_tol["config"]["incumbent_tolerance"]
    now = {**today, "incumbent_tolerance": 0.001}
    assert changed_settings(older_tol, now) == []
    assert changed_settings(older_tol, now, defaults) == ["incumbent_tolerance"]
    assert changed_settings(older_tol, today, defaults) == []
    line = markdown_sections({"smoke": older}, EXPERIMENTS, {"smoke": today})["all_experiments"]
    assert "(since changed: cmaes.popsize, horizon) |" in line
    assert (
        "since changed"
        not in markdown_sections({"smoke": rows}, EXPERIMENTS, {"smoke": today})["all_experiments"]
    )
