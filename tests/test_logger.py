"""The TensorBoard logger and the model figures: events written, then read back as TensorBoard
reads them (EventAccumulator, and the custom-scalars / hparams plugins on a data provider)."""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing import event_accumulator as ea

from bayes_policy_search.logger import ENV_STEPS_TAGS, Logger, dashboard_layout, flatten_config
from bayes_policy_search.plots import one_step_figure, trajectory_figure

ALL = {
    ea.COMPRESSED_HISTOGRAMS: 0,
    ea.IMAGES: 0,
    ea.AUDIO: 0,
    ea.SCALARS: 0,
    ea.HISTOGRAMS: 0,
    ea.TENSORS: 0,
}

# the tags each chart category must draw, as the agents log them
LEARNING_TAGS = [
    "eval/mean_return",
    "rollout/episode_return",
    "eval/mean_return_by_env_steps",
    "rollout/episode_return_by_env_steps",
]
MODEL_TAGS = [
    "rollout/imagined_return_H",
    "rollout/real_return_H",
    "model/dynamics_rmse/0",
    "model/dynamics_rmse/2",
    "model/dynamics_nll/1",
    "model/dynamics_calibration/0",
    "model/reward_rmse",
]
SEARCH_TAGS = [
    "cmaes_gen/best",
    "cmaes_gen/mean",
    "cmaes_gen/median",
    "cmaes_gen/sigma",
    "cmaes/best_fitness",
    "cmaes/mean_fitness",
    "cmaes/sigma",
    "cmaes/kept_incumbent",
]


def _acc(path: Path) -> ea.EventAccumulator:
    acc = ea.EventAccumulator(str(path), size_guidance=ALL)
    acc.Reload()
    return acc


def _steps(acc: ea.EventAccumulator, tag: str) -> list[int]:
    return [e.step for e in acc.Scalars(tag)]


def _values(acc: ea.EventAccumulator, tag: str) -> list[float]:
    return [e.value for e in acc.Scalars(tag)]


def _data_provider(logdir: Path):
    """TensorBoard's own multiplexer-backed data provider over ``logdir`` (all runs)."""
    from tensorboard.backend.event_processing import data_provider
    from tensorboard.backend.event_processing import plugin_event_multiplexer as pem
    from tensorboard.plugins import base_plugin

    mux = pem.EventMultiplexer()
    mux.AddRunsFromDirectory(str(logdir))
    mux.Reload()
    prov = data_provider.MultiplexerDataProvider(mux, str(logdir))
    return base_plugin.TBContext(
        logdir=str(logdir), multiplexer=mux, data_provider=prov, plugin_name_to_instance={}
    )


def _charts(layout: dict) -> dict[str, list[str]]:
    """{chart title: tag regexes} of a dashboard_layout dict."""
    return {t: c[1] for cat in layout.values() for t, c in cat.items()}


def _drawn(regexes: list[str], tag: str) -> bool:
    return any(re.match(r, tag) for r in regexes)


# ---------------------------------------------------------------------- the old surface


def test_scalar_text_and_signatures_kept(tmp_path):
    lg = Logger(tmp_path)
    for step in (1, 2, 3):
        lg.scalar("rollout/episode_return", -float(step), step)
    lg.text("hyperparameters", '{"a": 1}')
    lg.flush()
    acc = _acc(tmp_path)
    assert _steps(acc, "rollout/episode_return") == [1, 2, 3]
    assert _values(acc, "rollout/episode_return") == [-1.0, -2.0, -3.0]
    (text,) = acc.Tensors("hyperparameters/text_summary")
    assert b'{"a": 1}' in text.tensor_proto.string_val[0]
    lg.close()
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == []  # no sub-runs unused


def test_purge_step_per_axis(tmp_path):
    lg = Logger(tmp_path)
    for ep in range(1, 6):
        lg.scalar("rollout/episode_return", 0.0, ep)
        lg.generation(10 * ep, [1.0, 2.0], sigma=0.5)  # generations 10..50: all past step 3
    lg.close()
    time.sleep(1.1)  # event files are ordered by the second in their name, as on a real resume
    lg = Logger(tmp_path, purge_step=3, generation_purge_step=21)
    for ep in (3, 4):
        lg.scalar("rollout/episode_return", 1.0, ep)
        lg.generation(10 * ep, [3.0], sigma=0.25)
    lg.close()

    acc = _acc(tmp_path)
    assert _steps(acc, "rollout/episode_return") == [1, 2, 3, 4]
    assert _values(acc, "rollout/episode_return") == [0.0, 0.0, 1.0, 1.0]
    # the episode purge leaves the generation axis alone; that axis has its own purge step
    gen = _acc(tmp_path / "generations")
    assert _steps(gen, "cmaes_gen/best") == [10, 20, 30, 40]
    assert _values(gen, "cmaes_gen/sigma") == [0.5, 0.5, 0.25, 0.25]


# ---------------------------------------------------------------------- scalars on three axes


def test_episode_writes_finite_tags_and_env_steps_axis(tmp_path):
    with Logger(tmp_path) as lg:
        info = {
            "episode": 2,  # no namespace: skipped
            "random": True,
            "eval/mean_return": -150.0,
            "rollout/episode_return": np.float32(-170.0),
            "model/reward_rmse": float("nan"),  # non-finite: skipped
            "cmaes/kept_incumbent": True,
            "time/fit_s": 0.25,
            "model/dynamics_nll": torch.tensor(-1.5, dtype=torch.float64),
            "model/vector": torch.ones(2),  # not a scalar: skipped
            "note/text": "skipped",
        }
        lg.episode(2, info, env_steps=400)
        lg.episode(3, {"eval/mean_return": -120.0})  # no env_steps: episode axis only
    acc = _acc(tmp_path)
    tags = set(acc.Tags()["scalars"])
    assert tags == {
        "eval/mean_return",
        "rollout/episode_return",
        "cmaes/kept_incumbent",
        "time/fit_s",
        "model/dynamics_nll",
    }
    assert _steps(acc, "eval/mean_return") == [2, 3]
    assert _values(acc, "cmaes/kept_incumbent") == [1.0]
    assert _values(acc, "model/dynamics_nll") == [-1.5]
    env = _acc(tmp_path / "env_steps")
    assert set(env.Tags()["scalars"]) == {t + "_by_env_steps" for t in ENV_STEPS_TAGS}
    assert _steps(env, "eval/mean_return_by_env_steps") == [400]
    assert _values(env, "rollout/episode_return_by_env_steps") == [-170.0]


def test_generation_statistics(tmp_path):
    with Logger(tmp_path) as lg:
        lg.generation(7, np.array([3.0, 1.0, np.nan, 2.0, 10.0]), sigma=0.8)  # higher is better
        lg.generation(8, [np.inf, np.nan], sigma=0.7)  # nothing finite: sigma only
        with pytest.raises(ValueError, match=r"expected shape \(C,\).*\(2, 2\)"):
            lg.generation(9, np.zeros((2, 2)), sigma=1.0)
    gen = _acc(tmp_path / "generations")
    assert _steps(gen, "cmaes_gen/best") == [7]
    assert _values(gen, "cmaes_gen/best") == [10.0]
    assert _values(gen, "cmaes_gen/mean") == [4.0]
    assert _values(gen, "cmaes_gen/median") == [2.5]
    assert _steps(gen, "cmaes_gen/sigma") == [7, 8]
    assert _values(gen, "cmaes_gen/sigma") == pytest.approx([0.8, 0.7])
    assert "cmaes_gen/best" not in _acc(tmp_path).Tags()["scalars"]  # not on the episode axis


# ---------------------------------------------------------------------- custom scalars


@pytest.mark.parametrize(
    ("kind", "categories", "drawn"),
    [
        (
            "bps",
            ["1. Learning", "2. Model vs reality", "3. Search health"],
            LEARNING_TAGS + MODEL_TAGS + SEARCH_TAGS,
        ),
        ("pilco", ["1. Learning", "2. Model vs reality"], LEARNING_TAGS + MODEL_TAGS),
        ("ddpg", ["1. Learning"], LEARNING_TAGS),
    ],
)
def test_layout_written_and_names_the_tags(tmp_path, kind, categories, drawn):
    from tensorboard.plugins.custom_scalar import layout_pb2

    with Logger(tmp_path) as lg:
        lg.layout(kind)
    acc = _acc(tmp_path)
    assert "custom_scalars__config__" in acc.PluginTagToContent("custom_scalars")
    (event,) = acc.Tensors("custom_scalars__config__")
    layout = layout_pb2.Layout()
    layout.ParseFromString(event.tensor_proto.string_val[0])
    assert [c.title for c in layout.category] == categories
    regexes = [r for c in layout.category for ch in c.chart for r in ch.multiline.tag]
    for tag in drawn:
        assert _drawn(regexes, tag), tag
    for tag in sorted(set(LEARNING_TAGS + MODEL_TAGS + SEARCH_TAGS) - set(drawn)):
        assert not _drawn(regexes, tag), tag


def test_layout_charts_are_exact():
    charts = _charts(dashboard_layout("bps"))
    per_episode = charts["return per real episode (eval mean, training episode)"]
    assert not _drawn(per_episode, "eval/mean_return_by_env_steps")  # anchored, not a prefix
    assert not _drawn(per_episode, "eval/std_return")
    rmse = charts["dynamics one-step RMSE per output, new episode before it is added"]
    assert _drawn(rmse, "model/dynamics_rmse/11") and not _drawn(rmse, "model/dynamics_rmse")
    with pytest.raises(ValueError, match="kind"):
        dashboard_layout("ppo")  # type: ignore[arg-type]


def test_dashboard_as_tensorboard_serves_it(tmp_path):
    """Two runs of a sweep (bps, ddpg): the plugin merges the layouts into one dashboard, and
    its charts find their data in the sub-runs of the other axes."""
    from tensorboard import context
    from tensorboard.plugins.custom_scalar.custom_scalars_plugin import CustomScalarsPlugin
    from tensorboard.plugins.scalar.scalars_plugin import ScalarsPlugin

    with Logger(tmp_path / "bps_run") as lg:
        lg.layout("bps")
        lg.episode(1, {"eval/mean_return": -5.0}, env_steps=200)
        lg.generation(60, [1.0, 2.0, 4.0], sigma=1.5)
    with Logger(tmp_path / "ddpg_run") as lg:
        lg.layout("ddpg")
        lg.episode(1, {"eval/mean_return": -9.0}, env_steps=200)

    tb = _data_provider(tmp_path)
    tb.plugin_name_to_instance["scalars"] = ScalarsPlugin(tb)
    plugin = CustomScalarsPlugin(tb)
    rc = context.RequestContext()
    merged = json.loads(plugin.layout_impl(rc, ""))
    titles = [c["title"] for c in merged["category"]]
    assert titles == ["1. Learning", "2. Model vs reality", "3. Search health"]
    assert len(merged["category"][0]["chart"]) == 2  # ddpg's identical charts not repeated
    charts = {ch["title"]: ch["multiline"]["tag"] for c in merged["category"] for ch in c["chart"]}

    def served(run: str, chart: str) -> dict[str, list]:
        out: dict[str, list] = {}
        for regex in charts[chart]:
            out.update(plugin.scalars_impl(rc, run, regex, "")["tag_to_events"])
        return out

    env = served("ddpg_run/env_steps", "return against env steps (eval mean, training episode)")
    assert [(s, v) for _, s, v in env["eval/mean_return_by_env_steps"]] == [(200, -9.0)]
    gen = served(
        "bps_run/generations", "CMA-ES fitness per generation (imagined return: best, mean, median)"
    )
    assert sorted(gen) == ["cmaes_gen/best", "cmaes_gen/mean", "cmaes_gen/median"]
    assert gen["cmaes_gen/median"][0][1:] == (60, 2.0)


# ---------------------------------------------------------------------- figures


def _fake_episode(T: int = 30, S: int = 3, P: int = 4):
    rng = np.random.default_rng(0)
    real = np.cumsum(rng.normal(size=(T + 1, S)), axis=0)
    mean = real[1:] + 0.1 * rng.normal(size=(T, S))
    std = np.full((T, S), 0.3)
    imagined = real[None] + 0.1 * np.cumsum(rng.normal(size=(P, T + 1, S)), axis=1)
    return real, mean, std, imagined


def test_figures_logged_as_images(tmp_path):
    import matplotlib

    rc_before = dict(matplotlib.rcParams)
    pyplot_before = "matplotlib.pyplot" in sys.modules
    real, mean, std, imagined = _fake_episode()
    with Logger(tmp_path) as lg:
        for step in (1, 2):
            lg.figure("model/one_step", one_step_figure(real[1:], mean, std), step)
        fig = trajectory_figure(real, imagined, names=["cos", "sin", "omega"], title=None)
        assert [ax.get_ylabel() for ax in fig.axes] == ["cos", "sin", "omega"]
        assert len(fig.axes[0].lines) == 4 + 1  # P imagined + the real one
        lg.figure("model/imagined_trajectories", fig, 2)
    acc = _acc(tmp_path)
    assert set(acc.Tags()["images"]) == {"model/one_step", "model/imagined_trajectories"}
    assert [e.step for e in acc.Images("model/one_step")] == [1, 2]
    (img,) = acc.Images("model/imagined_trajectories")
    assert img.step == 2 and img.width == 700 and img.height > 300
    assert img.encoded_image_string[:8] == b"\x89PNG\r\n\x1a\n"
    # no global matplotlib state touched
    assert dict(matplotlib.rcParams) == rc_before
    assert ("matplotlib.pyplot" in sys.modules) == pyplot_before


def test_figure_shape_checks():
    real, mean, std, imagined = _fake_episode(T=5, S=2, P=3)
    with pytest.raises(ValueError, match=r"pred_mean: expected shape \(T, S\) = \(5, 2\)"):
        one_step_figure(real[1:], mean[:4], std)
    with pytest.raises(ValueError, match="non-negative"):
        one_step_figure(real[1:], mean, -std)
    with pytest.raises(ValueError, match=r"imagined: expected shape \(P, T\+1, S\)"):
        trajectory_figure(real, imagined[:, :5])
    with pytest.raises(ValueError, match="expected 2 names"):
        trajectory_figure(real, imagined, names=["x"])


def test_missing_matplotlib_message(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    hint = r"pip install 'bayes-policy-search\[plot\]'"
    real, mean, std, _ = _fake_episode(T=3, S=1)
    with pytest.raises(ImportError, match=hint):
        one_step_figure(real[1:], mean, std)
    with Logger(tmp_path) as lg, pytest.raises(ImportError, match=hint):
        lg.figure("model/one_step", object(), 1)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- hparams


@dataclasses.dataclass(frozen=True)
class _Cfg:
    horizon: int = 35
    sigma0: float = 2.0
    hidden: tuple[int, ...] = (8,)
    belief_input: bool = True
    reward_model: str | None = None
    cmaes: dict = dataclasses.field(default_factory=lambda: {"popsize": 16, "opts": {"tol": 1e-3}})


def test_flatten_config():
    assert flatten_config(_Cfg()) == {
        "horizon": 35,
        "sigma0": 2.0,
        "hidden": "(8,)",
        "belief_input": "True",
        "reward_model": "None",
        "cmaes.popsize": 16,
        "cmaes.opts.tol": 1e-3,
    }
    assert flatten_config({"a": np.float64(0.5), "b": [1, 2]}) == {"a": 0.5, "b": "[1, 2]"}
    with pytest.raises(TypeError, match="mapping or a dataclass"):
        flatten_config(3)


def test_hparams_in_the_run_dir_and_one_table(tmp_path):
    from tensorboard import context
    from tensorboard.plugins.hparams import (
        api_pb2,
        backend_context,
        list_session_groups,
        metadata,
    )

    for seed, ret in ((0, -150.0), (1, -180.0)):
        with Logger(tmp_path / f"run{seed}") as lg:
            lg.hparams(
                dataclasses.replace(_Cfg(), horizon=30 + seed),
                {"hparam/last_eval_return": ret, "hparam/episodes_to_threshold": float("nan")},
                step=5,
            )
    run = tmp_path / "run0"
    assert [p for p in run.iterdir() if p.is_dir()] == []  # no timestamped sub-run
    acc = _acc(run)
    content = acc.PluginTagToContent(metadata.PLUGIN_NAME)
    assert set(content) == {
        metadata.EXPERIMENT_TAG,
        metadata.SESSION_START_INFO_TAG,
        metadata.SESSION_END_INFO_TAG,
    }
    start = metadata.parse_session_start_info_plugin_data(content[metadata.SESSION_START_INFO_TAG])
    assert start.hparams["horizon"].number_value == 30
    assert start.hparams["cmaes.opts.tol"].number_value == 1e-3
    assert start.hparams["hidden"].string_value == "(8,)"
    exp = metadata.parse_experiment_plugin_data(content[metadata.EXPERIMENT_TAG])
    assert [m.name.tag for m in exp.metric_infos] == [
        "hparam/last_eval_return",
        "hparam/episodes_to_threshold",
    ]
    assert _steps(acc, "hparam/last_eval_return") == [5]

    # the plugin's table: one row per run directory, with its metrics
    tb = _data_provider(tmp_path)
    request = api_pb2.ListSessionGroupsRequest(
        start_index=0, slice_size=10, allowed_statuses=[api_pb2.STATUS_SUCCESS]
    )
    groups = list_session_groups.Handler(
        context.RequestContext(), backend_context.Context(tb), "", request
    ).run()
    rows = {
        g.name: (
            g.hparams["horizon"].number_value,
            {m.name.tag: m.value for m in g.metric_values}["hparam/last_eval_return"],
        )
        for g in groups.session_groups
    }
    assert rows == {"run0": (30.0, -150.0), "run1": (31.0, -180.0)}


def test_hparams_without_experiment(tmp_path):
    from tensorboard.plugins.hparams import metadata

    with Logger(tmp_path) as lg:
        lg.hparams({"lr": 1e-3}, {"hparam/x": 1.0}, experiment=False)
    content = _acc(tmp_path).PluginTagToContent(metadata.PLUGIN_NAME)
    assert set(content) == {metadata.SESSION_START_INFO_TAG, metadata.SESSION_END_INFO_TAG}
