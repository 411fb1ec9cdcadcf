"""``flowswarm report``: the figures of real run directories (written by ``flowswarm sim``),
checked as PNG files and through the matplotlib figures that make them: log axes,
legends outside the axes, every agent drawn, the paths on the maps, the methods
compared."""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

PNG = b"\x89PNG\r\n\x1a\n"
N = 12


def _sim(out: Path, scenario: str = "fig2", duration: float = 12.0, *overrides: str) -> Path:
    """A run directory, as ``flowswarm sim`` writes it (run in this process)."""
    from flowswarm.cli import main

    argv = ["sim", "--scenario", scenario, "--duration", str(duration), "--out", str(out),
            "--quiet"]
    for item in overrides:
        argv += ["--set", item]
    assert main(argv) == 0
    return out


@pytest.fixture(scope="module")
def fig2_runs(tmp_path_factory):
    """fig2 for 12 s (the first flow map is at t = 10 s) with each consensus method."""
    root = tmp_path_factory.mktemp("runs")
    started = time.monotonic()
    runs = {method: _sim(root / method, "fig2", 12.0, f"consensus.method={method}")
            for method in ("pi", "ratio", "finite_time", "centralized")}
    assert time.monotonic() - started < 60
    return runs


def _png(path: Path, minimum: int = 20_000) -> tuple[int, int]:
    """Check a PNG file; its (height, width) in pixels."""
    from matplotlib.image import imread

    data = path.read_bytes()
    assert data[:8] == PNG and len(data) > minimum, path
    image = imread(path)
    assert image.std() > 0.05, f"{path} looks blank"
    return image.shape[:2]


def _outside(figure, ax) -> bool:
    """Whether the axes' legend lies right of the axes (hides no line)."""
    renderer = figure.canvas.get_renderer()
    legend = ax.get_legend()
    return legend is not None and (legend.get_window_extent(renderer).x0
                                   >= ax.get_window_extent(renderer).x1 - 1)


def test_fig2_report_writes_every_figure(fig2_runs, tmp_path):
    from viz.report import make_report

    written = make_report(fig2_runs["pi"], tmp_path / "figures")
    assert [p.name for p in written] == [
        "fig2a_trajectories.png", "fig2b_coefficient_errors.png", "fig3_flow_maps.png",
        "fig_methods.png",
    ]
    for path in written:
        assert path.parent == tmp_path / "figures"
        _png(path)
    # without --out the figures go into the run directory
    assert make_report(fig2_runs["ratio"])[0].parent == fig2_runs["ratio"]


def test_fig2b_is_on_log_axes_with_every_agent_and_legends_outside(fig2_runs):
    from viz.report import RunData, draw_2b

    run = RunData(fig2_runs["pi"])
    figure = draw_2b(run, 5)
    figure.canvas.draw()
    errors, rmse, flow = figure.axes
    for ax in (errors, rmse, flow):
        assert ax.get_yscale() == "log"
        assert _outside(figure, ax), ax.get_title()
    coefficients = run.series["true_coefficients"].size
    labels = [line.get_label() for line in errors.get_lines()]
    assert sum(label.startswith("$|\\hat a_{5,") for label in labels) == coefficients
    assert "agent 5: RMSE over the coefficients" in labels
    assert "centralized filter: RMSE" in labels
    # every agent's RMSE is drawn (faintly), the focus agent's and the centralized on top
    faint = [line for line in rmse.get_lines() if line.get_alpha() is not None
             and line.get_alpha() < 0.5 and len(line.get_xdata()) == len(run.t)]
    assert len(faint) == N - 1
    labels = [line.get_label() for line in rmse.get_lines()]
    assert "agent 5 (coefficient RMSE)" in labels and "centralized" in labels
    # the errors converge: the focus agent's RMSE falls and ends near the centralized one
    focus = run.series["coef_rmse"][:, 5]
    central = run.series["coef_rmse_centralized"]
    assert focus[-1] < 0.3 * focus[0]
    assert focus[-1] / central[-1] == pytest.approx(1.0, abs=0.2)
    labels = [line.get_label() for line in flow.get_lines()]
    assert any(label.startswith("no-flow estimate") for label in labels)
    assert "on the path: centralized" in labels


def test_fig3_maps_show_the_paths_flown(fig2_runs):
    from viz.report import RunData, draw_3, smooth_paths

    run = RunData(fig2_runs["pi"])
    figure = draw_3(run, 5, samples=41)
    figure.canvas.draw()
    maps = [ax for ax in figure.axes if ax.get_title().startswith("percent flow error")]
    assert [ax.get_title().split("\n")[0] for ax in maps] == [
        "percent flow error of agent 5 at t = 10 s", "percent flow error of agent 5 at t = 12 s"]
    for ax, when in zip(maps, (10.0, 12.0), strict=True):
        paths = [line for line in ax.get_lines() if line.get_alpha() is not None
                 and line.get_alpha() <= 0.3]
        assert len(paths) == 1  # all paths as one faint line, NaN between agents
        x = np.asarray(paths[0].get_xdata(), dtype=float)
        flown = smooth_paths(run, run.index_at(when))  # the paths up to the map's time
        assert np.isnan(x).sum() == N and len(x) == N * (len(flown) + 1)
        np.testing.assert_allclose(x[: len(flown)], flown[:, 0].real)
        assert np.nanmin(x) > -0.1 and np.nanmax(x) < 10.1  # on the domain (arcs may graze)
    # above each map, the estimated flow of that time (the note's Fig. 3a and 3b)
    arrows = [ax for ax in figure.axes if "estimated (gold) flow" in ax.get_title()]
    assert [ax.get_title().split("\n")[1].split(";")[0] for ax in arrows] == [
        "of agent 5 at t = 10 s", "of agent 5 at t = 12 s"]
    early, late = (ax.collections[0].U + 1j * ax.collections[0].V for ax in arrows)
    assert not np.allclose(early, late)  # each from its own time's estimate


def test_coarse_series_paths_are_the_curves_flown(tmp_path):
    """With output.metrics_every = 10 the paths are joined by Hermite arcs; they pass
    through the samples and, between them, near the positions of a finely sampled run."""
    from viz.report import RunData, smooth_paths

    coarse = RunData(_sim(tmp_path / "coarse", "fig2", 6.0, "output.metrics_every=10"))
    fine = RunData(_sim(tmp_path / "fine", "fig2", 6.0, "output.metrics_every=1"))
    paths = smooth_paths(coarse, len(coarse.t) - 1, per_sample=10)
    assert paths.shape == (10 * (len(coarse.t) - 1) + 1, N)
    np.testing.assert_allclose(paths[::10], coarse.series["positions"], atol=1e-12)
    # every 0.1 s in between: the same dynamics, sampled every step
    flown = fine.series["positions"][: len(paths)]
    error = np.abs(paths - flown).max(axis=1)
    samples = coarse.series["positions"]
    s = np.linspace(0.0, 1.0, 10, endpoint=False)[None, :, None]
    chords = np.concatenate([(samples[:-1, None] * (1 - s) + samples[1:, None] * s).reshape(
        -1, N), samples[-1:]])
    straight = np.abs(chords - flown).max(axis=1)
    assert error.max() < 0.5 * straight.max()
    assert np.median(error) < 0.05 * np.median(straight)
    # once the vehicles turn at about omega0 (after the first turns onto their circles),
    # within a centimetre of the path flown, on arcs a metre long
    settled = fine.t[: len(paths)] >= 2.0
    assert error[settled].max() < 0.01, error[settled].max()
    # finely sampled series are drawn as they are
    assert smooth_paths(fine, 20).shape == (21, N)


@pytest.mark.slow
def test_report_without_true_coefficients_draws_flow_errors(tmp_path):
    """fig3 (a Fourier flow outside the span of the basis): Fig. 2b becomes the path and
    domain flow errors with the no-flow line; the maps still show the paths."""
    from viz.report import RunData, draw_flow_rmse, make_report

    run_dir = _sim(tmp_path / "fig3", "fig3", 12.0)
    written = make_report(run_dir, tmp_path / "figures")
    assert [p.name for p in written] == [
        "fig2a_trajectories.png", "fig2b_flow_rmse.png", "fig3_flow_maps.png",
        "fig_methods.png",
    ]
    for path in written:
        _png(path)
    run = RunData(run_dir)
    assert "true_coefficients" not in run.series
    figure = draw_flow_rmse(run, 5)
    figure.canvas.draw()
    on_path, domain = figure.axes
    for ax in (on_path, domain):
        assert ax.get_yscale() == "log" and _outside(figure, ax)
    assert any(line.get_label().startswith("no-flow estimate") for line in domain.get_lines())
    gap, label = run.estimate_gap()
    assert "no true coefficients" in label and np.isfinite(gap[1:]).all()


def test_methods_are_compared(fig2_runs, tmp_path):
    from viz.report import RunData, draw_methods, make_comparison

    dirs = [fig2_runs[m] for m in ("pi", "ratio", "finite_time", "centralized")]
    written = make_comparison(dirs, tmp_path / "compare")
    assert written == [tmp_path / "compare" / "fig_methods.png"]
    _png(written[0])
    runs = [RunData(d) for d in dirs]
    figure = draw_methods(runs)
    figure.canvas.draw()
    gap, bars, ratio = figure.axes
    assert gap.get_yscale() == "log" and ratio.get_yscale() == "linear"
    # the ratio itself, with its sign: the centralized baseline is 1, not |1 - 1| = 0
    drawn = {line.get_label(): line.get_ydata() for line in ratio.get_lines()}
    np.testing.assert_allclose(np.asarray(drawn["centralized"], dtype=float)[1:], 1.0)
    assert ratio.get_ylabel() == "worst / centralized"
    labels = [text.get_text() for text in gap.get_legend().get_texts()]
    assert [label.split(":")[0] for label in labels] == ["pi", "ratio", "finite_time",
                                                          "centralized"]
    heights = [patch.get_height() for patch in bars.patches]
    summaries = [json.loads((d / "summary.json").read_text()) for d in dirs]
    assert heights == [s["messages_per_step"] for s in summaries]
    # centralized: the centres over the edges, and every input up to a centre and back
    assert heights[3] == heights[0] / 10 + 2 * N
    assert [t.get_text() for t in bars.get_xticklabels()] == ["pi", "ratio", "finite_time",
                                                             "centralized"]
    # the exact methods sit at rounding level, the iterative ones far above
    finals = {run.method: run.estimate_gap()[0][-1] for run in runs}
    assert finals["finite_time"] < 1e-9 and finals["centralized"] < 1e-9
    assert finals["pi"] > 1e-4


def test_two_runs_of_one_method_are_drawn_apart(fig2_runs, tmp_path):
    from viz.report import RunData, draw_methods

    again = tmp_path / "again"
    shutil.copytree(fig2_runs["pi"], again)
    figure = draw_methods([RunData(fig2_runs["pi"]), RunData(again)])
    lines = figure.axes[0].get_lines()
    assert len({line.get_color() for line in lines}) == 2
    assert len({line.get_label() for line in lines}) == 2


def test_report_command_one_or_several_directories(fig2_runs, tmp_path):
    from agent.errors import ConfigError
    from viz.report import report_command

    one = report_command([fig2_runs["pi"]], tmp_path / "one")
    assert [p.name for p in one][-1] == "fig_methods.png" and len(one) == 4
    several = report_command([fig2_runs["pi"], fig2_runs["finite_time"]], tmp_path / "two")
    assert several == [tmp_path / "two" / "fig_methods.png"]
    with pytest.raises(ConfigError, match="--out"):
        report_command([fig2_runs["pi"], fig2_runs["ratio"]])
    with pytest.raises(ConfigError, match="--focus-agent"):
        report_command([fig2_runs["pi"], fig2_runs["ratio"]], tmp_path / "x", focus_agent=2)
    with pytest.raises(ConfigError, match="focus-agent must be"):
        report_command([fig2_runs["pi"]], tmp_path / "y", focus_agent=N)


def test_comparison_refuses_runs_that_differ_in_more_than_the_method(fig2_runs, tmp_path):
    from agent.errors import ConfigError
    from viz.report import make_comparison

    other = _sim(tmp_path / "seed1", "fig2", 2.0, "run.seed=1")
    with pytest.raises(ConfigError, match="seed"):
        make_comparison([fig2_runs["pi"], other], tmp_path / "out")
    with pytest.raises(ConfigError, match="not a run directory"):
        make_comparison([fig2_runs["pi"], tmp_path], tmp_path / "out")
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    (sweep / "results.csv").write_text("seed\n")
    with pytest.raises(ConfigError, match="it is a sweep directory: report it on its own"):
        make_comparison([fig2_runs["pi"], sweep], tmp_path / "out")


def test_report_cli_writes_the_figures(fig2_runs, tmp_path, capsys):
    from flowswarm.cli import main

    assert main(["report", str(fig2_runs["pi"]), "--out", str(tmp_path / "cli")]) == 0
    printed = capsys.readouterr().out
    for name in ("fig2a_trajectories", "fig2b_coefficient_errors", "fig3_flow_maps",
                 "fig_methods"):
        assert f"wrote {tmp_path / 'cli' / name}.png" in printed


def test_report_cli_compares_several_directories(fig2_runs, tmp_path, capsys):
    from flowswarm.cli import build_parser, main

    try:
        build_parser().parse_args(["report", "a", "b"])
    except SystemExit:
        pytest.skip("flowswarm/cli.py takes one RUN_DIR yet (see viz.report.report_command)")
    out = tmp_path / "compare"
    assert main(["report", str(fig2_runs["pi"]), str(fig2_runs["ratio"]), "--out",
                 str(out)]) == 0
    assert f"wrote {out / 'fig_methods.png'}" in capsys.readouterr().out
    assert main(["report", str(fig2_runs["pi"]), str(fig2_runs["ratio"])]) == 2


def test_report_without_matplotlib_says_what_to_install(monkeypatch, tmp_path):
    from viz.report import ReportDependencyError, make_comparison, make_report

    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)  # import now fails, as if not installed
    with pytest.raises(ReportDependencyError, match=r"pip install -e '\.\[report\]'"):
        make_report(tmp_path)
    with pytest.raises(ReportDependencyError):
        make_comparison([tmp_path, tmp_path], tmp_path)


@pytest.mark.parametrize("damaged", ["timeseries.npz", "summary.json"])
def test_report_on_a_damaged_run_is_one_line_and_status_2(fig2_runs, tmp_path, capsys, damaged):
    """A timeseries.npz cut short (a run killed while writing) once gave a BadZipFile
    traceback."""
    from flowswarm.cli import main

    run = tmp_path / "damaged"
    shutil.copytree(fig2_runs["pi"], run)
    path = run / damaged
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    assert main(["report", str(run), "--out", str(tmp_path / "figures")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a damaged run" in err[0] and "Traceback" not in err[0]
    assert not list(tmp_path.glob("figures/*.png"))  # nothing drawn from half a run


def test_a_run_that_stopped_early_says_so_in_every_title(fig2_runs, tmp_path):
    """An interrupted run (``"complete": false``) is drawn with where it stopped in its
    name, so that "at the end" reads as the end of what was flown."""
    from viz.report import RunData, draw_2b

    run = tmp_path / "stopped"
    shutil.copytree(fig2_runs["pi"], run)
    summary = json.loads((run / "summary.json").read_text())
    summary["complete"] = False
    (run / "summary.json").write_text(json.dumps(summary))
    data = RunData(run)
    assert data.name == "fig2 (stopped early at t = 12 s of 12 s)"
    figure = draw_2b(data, 5)
    assert all("stopped early" in ax.get_title() for ax in figure.axes[:1])
    assert "stopped early" not in RunData(fig2_runs["pi"]).name


def test_the_turn_is_marked_on_the_tracking_figure(tmp_path):
    """fig2-turn's coefficient and flow errors, and the methods figure, carry a line where
    the flow turned."""
    from viz.report import RunData, draw_2a, draw_2b, draw_3, draw_methods

    run = _sim(tmp_path / "turn", "fig2-turn", 8.0, "flow.turn={at=4.0,degrees=90.0}")
    figure = draw_2b(RunData(run), 5)
    for ax in figure.axes:
        assert any(list(line.get_xdata()) == [4.0, 4.0] for line in ax.get_lines())
    labels = figure.axes[-1].get_legend_handles_labels()[1]
    assert "the flow turns 90 deg (t = 4 s)" in labels
    # the figures of one time after the turn say so
    after = "after the flow turned 90 deg at t = 4 s"
    assert after in draw_2a(RunData(run)).axes[0].get_title()
    arrows = [ax for ax in draw_3(RunData(run), 5, samples=21).axes
              if "estimated (gold) flow" in ax.get_title()]
    assert arrows and after in arrows[-1].get_title()
    methods = draw_methods([RunData(run)])
    gap, _, ratio = methods.axes
    for ax in (gap, ratio):
        assert any(list(line.get_xdata()) == [4.0, 4.0] for line in ax.get_lines())
    assert "the flow turns 90 deg (t = 4 s)" in gap.get_legend_handles_labels()[1]
