"""Tests for viz/: Rerun recordings read back with Rerun's own tools (``rerun.chunk``
and ``rerun rrd``), the dashboard blueprint read back from the file, the live viewer
following a real distributed run, the viewer's exits, and the serve sink.

Rerun analytics are off for everything these tests start (tests/conftest.py).
Nothing here imports ``rerun`` before that fixture has run. No mocks: every
recording is a real file written by the SDK, every run a real run.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
import urllib.request
import warnings
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import REPO, environment, finish, flowswarm, free_port

STEPS = 30  # fig2 with a 3 s duration: steps 0..30
N = 12
#: Simulated seconds between the refreshes of the flow maps (SwarmLogger's map_every).
MAP_EVERY = 0.5


def _rerun_cli() -> str:
    import rerun_cli  # only locates the binary; does not import the SDK

    return str(Path(rerun_cli.__file__).parent / "rerun")


def _spec(scenario: str = "fig2", duration: float = STEPS / 10, overrides=(), **options):
    from agent.spec import load_spec

    return load_spec(scenario, list(overrides), duration=duration, **options)


def _read(path: Path):
    """``{entity: temporal rows}``, ``{entity: static?}``, timelines, the store, the reader."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a file without footer warns; read it anyway
        reader = RrdReader(str(path))
        try:
            store = reader.store()
        except Exception:
            store = reader.stream().collect()
    rows: dict[str, int] = defaultdict(int)
    static: dict[str, bool] = defaultdict(bool)
    timelines: set[str] = set()
    for chunk in store.stream():
        if chunk.is_static:
            static[chunk.entity_path] = True
        else:
            rows[chunk.entity_path] += chunk.num_rows
            timelines |= set(chunk.timeline_names)
    return rows, static, timelines, store, reader


def _column(store, entity: str, name: str, with_time: bool = False) -> list:
    """One column of an entity's temporal rows, in (sim_time, step) order."""
    rows = []
    for chunk in store.stream():
        if chunk.entity_path == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            if name not in batch.schema.names:
                continue
            times = batch.column("sim_time").cast("int64").to_pylist()
            steps = batch.column("step").to_pylist()
            rows += list(zip(times, steps, batch.column(name).to_pylist(), strict=True))
    rows.sort(key=lambda row: (row[0], row[1]))
    if with_time:
        return [(t / 1e9, value) for t, _, value in rows]
    return [value for _, _, value in rows]


def _static(store, entity: str, name: str):
    """The static value of one component of an entity."""
    for chunk in store.stream():
        if chunk.entity_path == entity and chunk.is_static:
            batch = chunk.to_record_batch()
            if name in batch.schema.names:
                return batch.column(name).to_pylist()[0]
    raise AssertionError(f"no static {name} on {entity}")


def _views(path: Path) -> list[dict]:
    """The views of the file's blueprint: class, name, origin, contents, legend visibility."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    store = reader.store(store=reader.blueprints()[0])
    found: dict[str, dict] = defaultdict(dict)
    for chunk in store.stream():
        parts = chunk.entity_path.strip("/").split("/")
        if parts[0] != "view":
            continue
        batch = chunk.to_record_batch()
        view = found[parts[1]]
        for name in batch.schema.names:
            if ":" not in name:
                continue  # row ids and the blueprint's own timeline
            value = batch.column(name).to_pylist()[0]
            if name == "ViewBlueprint:class_identifier":
                view["class"] = value[0]
            elif name == "ViewBlueprint:display_name":
                view["name"] = value[0]
            elif name == "ViewBlueprint:space_origin":
                view["origin"] = value[0]
            elif name == "ViewContents:query":
                view["contents"] = list(value)
            elif name == "PlotLegend:visible":
                view["legend"] = value[0]
    return list(found.values())


def _map_refreshes(times) -> int:
    """Flow-map refreshes of frames at ``times``: every MAP_EVERY seconds and the last."""
    count, last = 0, -np.inf
    for number, t in enumerate(times):
        if t - last >= MAP_EVERY - 1e-9 or number == len(times) - 1:
            count, last = count + 1, t
    return count


def _save_blueprint(blueprint, path: Path) -> Path:
    """A file with only ``blueprint``, to read it back with :func:`_views`."""
    import rerun as rr

    recording = rr.RecordingStream("flowswarm", recording_id="blueprint-only")
    recording.save(path, default_blueprint=blueprint)
    recording.log("x", rr.TextLog("nothing"))
    recording.flush()
    recording.disconnect()
    return path


# ------------------------------------------------------------ engine recording


@pytest.fixture(scope="module")
def engine_rrd(tmp_path_factory):
    from simworld.engine import run
    from viz.engine_view import engine_recording

    spec = _spec()
    path = tmp_path_factory.mktemp("engine") / "sim.rrd"
    started = time.perf_counter()
    with engine_recording(spec, ["save", str(path)], path.parent) as observer:
        result = run(spec, observer=observer)
    return path, spec, result, time.perf_counter() - started


def test_engine_recording_verifies_and_has_every_entity(engine_rrd):
    from viz import entities as e

    path, _, _, elapsed = engine_rrd
    assert elapsed < 30
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(path)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    printed = subprocess.run([_rerun_cli(), "rrd", "print", str(path)], capture_output=True,
                             text=True, timeout=60)
    assert printed.returncode == 0, printed.stderr
    live_only = {e.EVENTS, e.NETWORK_TOTAL, e.NETWORK_WIRE,
                 *(f"network/{name}" for name in e.COUNTERS)}
    for entity in e.ENTITY_PATHS:
        if entity not in live_only:
            assert f"/{entity}" in printed.stdout, entity
    for entity in e.LOG10_ENTITIES:
        assert "log10" in entity  # the log10 values are named for it


def test_engine_recording_entities_timelines_and_rows(engine_rrd):
    from viz import entities as e

    path, _, result, _ = engine_rrd
    rows, static, timelines, _, reader = _read(path)
    assert [(r.application_id, r.recording_id) for r in reader.recordings()] == [
        ("flowswarm", "fig2-sim")
    ]
    assert len(reader.blueprints()) == 1
    assert {"sim_time", "step"} <= timelines
    assert "log_time" not in timelines
    for entity in (e.DOMAIN, e.TRUE_FLOW, e.AGENTS, e.ESTIMATE_FOCUS, e.COEF_RMSE,
                   e.ERROR_MAP, e.ERROR_SCALE_BAR, e.ERROR_SCALE_LABELS, *e.LOG10_ENTITIES):
        assert static[f"/{entity}"], entity
    # one row per recorded step (every output.metrics_every steps, and the last)
    steps = len(result.series["t"])
    every = int(engine_rrd[1].output.metrics_every)
    assert steps == STEPS // every + 1 + (STEPS % every > 0)
    for entity in (*e.FRAME_ENTITIES, e.CENTRE_ESTIMATES, e.COEF_RMSE, e.FLOW_RMSE,
                   e.FLOW_RMSE_PATH, *e.LOG10_ENTITIES,
                   *(f"metrics/{name}" for name in e.SCALAR_METRICS)):
        assert rows[f"/{entity}"] == steps, entity
    # flow maps every half simulated second (of the recorded steps) and at the end
    for entity in (e.ESTIMATE_FOCUS, e.ESTIMATE_MEAN, e.ERROR_MAP):
        assert rows[f"/{entity}"] == _map_refreshes(result.series["t"]), entity
    assert not any(name.startswith("/network") for name in rows)  # no network in-process


def test_engine_recording_values_match_the_run(engine_rrd):
    path, _, result, _ = engine_rrd
    _, _, _, store, _ = _read(path)
    series = result.series
    times = [t for t, _ in _column(store, "/swarm/agents", "Points2D:positions", True)]
    np.testing.assert_allclose(times, series["t"], atol=1e-6)
    logged = np.array(_column(store, "/swarm/agents", "Points2D:positions"))  # (T, N, 2)
    assert logged.shape == (len(series["t"]), N, 2)
    truth = series["positions"]
    np.testing.assert_allclose(logged[..., 0], truth.real, atol=1e-5)
    np.testing.assert_allclose(logged[..., 1], 10.0 - truth.imag, atol=1e-5)  # y flipped
    coef = np.array(_column(store, "/metrics/coef_rmse", "Scalars:scalars"))  # (T, N + 1)
    np.testing.assert_allclose(coef[:, :N], series["coef_rmse"], rtol=1e-12)
    np.testing.assert_allclose(coef[:, N], series["coef_rmse_centralized"], rtol=1e-12)
    path_rmse = np.array(_column(store, "/metrics/flow_rmse_path", "Scalars:scalars"))
    np.testing.assert_allclose(path_rmse[:, :N], series["flow_rmse_path"], rtol=1e-12)
    np.testing.assert_allclose(path_rmse[:, N], series["flow_rmse_path_centralized"],
                               rtol=1e-12)
    spread = np.array(_column(store, "/metrics/center_spread", "Scalars:scalars"))[:, 0]
    np.testing.assert_allclose(spread, series["center_spread"], rtol=1e-12)


def test_log10_entities_hold_log10_of_the_series(engine_rrd):
    from viz import entities as e

    path, spec, result, _ = engine_rrd
    _, _, _, store, _ = _read(path)
    series, focus = result.series, spec.focus_agent

    def logged(entity):
        return np.array(_column(store, f"/{entity}", "Scalars:scalars"))

    for name, entity, per_agent in (
        ("coef_rmse", e.LOG_COEF_RMSE, e.PER_AGENT_LOG_COEF_RMSE),
        ("flow_rmse_path", e.LOG_FLOW_RMSE_PATH, e.PER_AGENT_LOG_FLOW_RMSE_PATH),
    ):
        values = series[name]
        expected = np.stack([values.max(axis=1), np.median(values, axis=1), values[:, focus],
                             series[f"{name}_centralized"]], axis=1)
        np.testing.assert_allclose(logged(entity), np.log10(expected), atol=1e-12)
        np.testing.assert_allclose(logged(per_agent), np.log10(values), atol=1e-12)
    flow = logged(e.LOG_FLOW_RMSE)
    np.testing.assert_allclose(flow[:, 2], np.log10(series["flow_rmse_centralized"]), atol=1e-12)
    np.testing.assert_allclose(flow[:, 3], np.log10(series["flow_rmse_zero"]), atol=1e-12)
    gap = logged(e.LOG_ESTIMATE_GAP)[:, 0]
    finite = series["estimate_gap"] > 0
    np.testing.assert_allclose(gap[finite], np.log10(series["estimate_gap"][finite]), atol=1e-12)
    # the summary series have short legends: four names, whatever N
    names = _static(store, f"/{e.LOG_COEF_RMSE}", "SeriesLines:names")
    assert names == ["worst agent", "median agent", f"agent {focus} (focus)", "centralized"]
    assert len(_static(store, f"/{e.PER_AGENT_LOG_COEF_RMSE}", "SeriesLines:names")) == N
    assert _static(store, f"/{e.LOG_FLOW_RMSE}", "SeriesLines:names")[-1].startswith(
        "no-flow")


def test_error_map_has_a_colour_scale_and_a_colour_bar(engine_rrd):
    from simworld.metrics import FlowGrid
    from simworld.truth import build_flow
    from viz import entities as e

    path, spec, result, _ = engine_rrd
    _, _, _, store, _ = _read(path)
    low, high = e.ERROR_LOG10_RANGE
    assert _column(store, f"/{e.ERROR_MAP}", "DepthImage:depth_range")[-1] == [[low, high]]
    import rerun as rr

    viridis = [rr.components.Colormap.Viridis.value]
    assert _column(store, f"/{e.ERROR_MAP}", "DepthImage:colormap")[-1] == viridis
    # the last map is the focus agent's error at the end, log10 percent, north up
    buffer = _column(store, f"/{e.ERROR_MAP}", "DepthImage:buffer")[-1][0]
    shape = FlowGrid.build(spec.basis, build_flow(spec), 51).shape
    image = np.frombuffer(bytes(buffer), dtype=np.float32).reshape(shape)
    grid = FlowGrid.build(spec.basis, build_flow(spec), 51)
    expected = e.error_image(grid, result.series["estimates"][-1, spec.focus_agent])
    np.testing.assert_allclose(image, expected, atol=1e-6)
    assert low <= image.min() and image.max() <= high
    # placed on the domain: pixel centres on the grid points
    scale = _static(store, f"/{e.ERROR_MAP}", "Transform3D:scale")
    np.testing.assert_allclose(scale[0][:2], [10.0 / 50, 10.0 / 50], rtol=1e-6)
    # the colour bar: the same colour scale, with the percent ticks labelled
    assert _static(store, f"/{e.ERROR_SCALE_BAR}", "DepthImage:depth_range") == [[low, high]]
    assert _static(store, f"/{e.ERROR_SCALE_BAR}", "DepthImage:colormap") == viridis
    labels = _static(store, f"/{e.ERROR_SCALE_LABELS}", "Points2D:labels")
    assert labels == ["<= 1 %", "10 %", "100 %", ">= 1000 %"]


def test_follow_transform_is_the_mean_circle_centre(engine_rrd):
    from agent.steering import circle_centre, course
    from simworld.truth import build_flow
    from viz import entities as e

    path, spec, result, _ = engine_rrd
    _, _, _, store, _ = _read(path)
    flow = build_flow(spec)
    positions, headings = result.series["positions"], result.series["headings"]
    expected = []
    for r, theta in zip(positions, headings, strict=True):
        _, unit = course(theta, flow.velocity(r))
        middle = circle_centre(r, unit, spec.omega0).mean()
        expected.append([middle.real, 10.0 - middle.imag, 0.0])
    translation = np.array(_column(store, f"/{e.FOLLOW}", "Transform3D:translation"))[:, 0]
    np.testing.assert_allclose(translation, expected, atol=1e-5)


def test_estimated_flow_arrows_are_clipped(tmp_path):
    import rerun as rr

    from simworld.truth import build_flow
    from viz import entities as e

    spec = _spec()
    flow = build_flow(spec)
    path = tmp_path / "wild.rrd"
    recording = rr.RecordingStream("flowswarm", recording_id="wild")
    recording.save(path)
    logger = e.SwarmLogger(recording, spec, flow, spec.focus_agent, batch=1)
    wild = np.tile(flow.coefficients * 40.0, (N, 1))  # |fhat| up to 20, far above the clip
    wild[0] = flow.coefficients  # agent 0 has it right: the mean is still wild
    logger.log(e.Frame(step=0, t=0.0, positions=None, headings=None, estimates=wild,
                       final=True))
    logger.flush()
    recording.disconnect()
    _, _, _, store, _ = _read(path)
    clip = float(spec.estimator.clip)
    for entity in (e.ESTIMATE_FOCUS, e.ESTIMATE_MEAN):
        vectors = np.array(_column(store, f"/{entity}", "Arrows2D:vectors")[-1])
        lengths = np.hypot(vectors[:, 0], vectors[:, 1])
        assert lengths.max() == pytest.approx(clip, rel=1e-5), entity
    # short arrows keep their length
    truth_logger_vectors = e.clip_speed(np.array([0.3 + 0.1j, 3.0 + 4.0j]), clip)
    np.testing.assert_allclose(truth_logger_vectors, [0.3 + 0.1j, clip * (0.6 + 0.8j)])


def test_trails_are_the_curves_flown_between_coarse_frames(tmp_path):
    """Frames every 5 steps (output.metrics_every = 5): the trails, at evenly spaced
    times, follow the path flown (known here from a run recording every step)."""
    import rerun as rr

    from simworld.engine import run
    from simworld.truth import build_flow
    from viz import entities as e
    from viz.engine_view import engine_observer

    fine = run(_spec(duration=12.0, overrides=["output.metrics_every=1"])).series
    spec = _spec(duration=12.0, overrides=["output.metrics_every=5"])
    path = tmp_path / "trails.rrd"
    recording = rr.RecordingStream("flowswarm", recording_id="trails")
    recording.save(path)
    logger = e.SwarmLogger(recording, spec, build_flow(spec), spec.focus_agent)
    run(spec, observer=engine_observer(logger))
    recording.disconnect()
    _, _, _, store, _ = _read(path)
    strips = np.array(_column(store, f"/{e.TRAILS}", "LineStrips2D:strips")[-1])
    assert strips.shape == (N, logger.trail_points + 1, 2)
    times = np.linspace(12.0 - logger.trail_seconds, 12.0, logger.trail_points + 1)
    steps = np.rint(times / spec.dt).astype(int)
    flown = fine["positions"][steps].T  # (N, points), complex
    error = np.hypot(strips[..., 0] - flown.real, strips[..., 1] - (10.0 - flown.imag))
    assert error[:, -1].max() < 1e-5  # the trail ends where the agent is
    assert error.max() < 0.02, error.max()  # within 2 cm of the path, 0.5 s between frames


def test_live_frames_get_path_flow_errors_from_the_positions_they_carry(tmp_path):
    """The live viewer's metrics have no path flow error: the logger computes it from
    the true positions of the last orbit, as the world's recorder does."""
    import rerun as rr

    from simworld.engine import run
    from simworld.metrics import path_flow_error
    from simworld.truth import build_flow
    from viz import entities as e

    spec = _spec()
    flow = build_flow(spec)
    path = tmp_path / "live-like.rrd"
    recording = rr.RecordingStream("flowswarm", recording_id="live-like")
    recording.save(path)
    logger = e.SwarmLogger(recording, spec, flow, spec.focus_agent, batch=1)
    kept: list = []

    def observe(step, t, truth, agents, centralized, latest) -> None:
        if step % 2:
            return  # the world's truth comes every other step
        logger.log(e.Frame(step=step, t=t, positions=truth.position, headings=truth.heading,
                           estimates=agents.estimate, centralized=centralized,
                           metrics={"flow_rmse": latest["flow_rmse"]}))
        kept.append((t, truth.position.copy(), agents.estimate.copy(), centralized.copy()))

    run(spec, observer=observe)
    logger.flush()
    recording.disconnect()
    _, _, _, store, _ = _read(path)
    logged = np.array(_column(store, f"/{e.FLOW_RMSE_PATH}", "Scalars:scalars"))
    assert logged.shape == (len(kept), N + 1)
    orbit = 2 * np.pi / abs(spec.omega0)
    t, _, estimates, centralized = kept[-1]
    window = np.concatenate([p for s, p, _, _ in kept if s >= t - orbit])
    psi, truth = spec.basis.evaluate(window), flow.velocity(window)
    np.testing.assert_allclose(logged[-1, :N], path_flow_error(psi, truth, estimates),
                               rtol=1e-12)
    assert logged[-1, N] == pytest.approx(
        float(path_flow_error(psi, truth, centralized[None])[0]), rel=1e-12)
    log10 = np.array(_column(store, f"/{e.LOG_FLOW_RMSE_PATH}", "Scalars:scalars"))
    np.testing.assert_allclose(log10[:, 3], np.log10(logged[:, N]), atol=1e-12)


# ------------------------------------------------------------ the dashboard blueprint


def test_dashboard_blueprint_has_the_follow_view_and_log10_series(engine_rrd):
    from viz import entities as e

    listed = _views(engine_rrd[0])
    views = {view["origin"]: view for view in listed}
    follow = views[f"/{e.FOLLOW}"]
    assert follow["class"] == "2D" and "Following the formation" in follow["name"]
    assert "+ /swarm/**" in follow["contents"] and f"+ /{e.TRUE_FLOW}" in follow["contents"]
    domain = [v for v in listed if v["name"].startswith("Domain")][0]
    assert domain["origin"] == "/" and domain["class"] == "2D"
    assert "clipped" in domain["name"] and "clipped" in follow["name"]
    error = [v for v in listed if "percent flow error" in v["name"]][0]
    assert "+ /flow/error/**" in error["contents"] and "log colour scale" in error["name"]
    for entity in (e.LOG_COEF_RMSE, e.LOG_FLOW_RMSE_PATH, e.LOG_FLOW_RMSE):
        view = views[f"/{entity}"]
        assert view["class"] == "TimeSeries" and "log10" in view["name"]
        assert view["legend"] is True  # four entries, whatever N
    for entity in (e.PER_AGENT_LOG_COEF_RMSE, e.PER_AGENT_LOG_FLOW_RMSE_PATH):
        assert views[f"/{entity}"]["legend"] is False  # N entries: named on hover instead
    assert f"/{e.NETWORK_TOTAL}" in views and f"/{e.NETWORK_WIRE}" in views


def test_dashboard_without_true_coefficients_has_no_coefficient_views(tmp_path):
    from simworld.truth import build_flow
    from viz import entities as e
    from viz.blueprint import for_run

    spec = _spec("fig3", 1.0)
    flow = build_flow(spec)
    assert not flow.in_span
    origins = {v["origin"] for v in _views(_save_blueprint(for_run(spec, flow, 3),
                                                           tmp_path / "bp.rrd"))}
    assert f"/{e.FOLLOW}" in origins and f"/{e.LOG_FLOW_RMSE_PATH}" in origins
    assert f"/{e.LOG_COEF_RMSE}" not in origins and f"/{e.COEF_RMSE}" not in origins


# ------------------------------------------------------------ live viewer of a real run


_DONE = re.compile(r"viz done \((?P<reason>[^)]*)\): (?P<frames>\d+) frames logged, (?P<c>\{.*\})")


def _viz_counters(log: Path) -> tuple[int, dict]:
    match = _DONE.search(log.read_text(errors="replace"))
    assert match, log.read_text(errors="replace")[-2000:]
    counters = json.loads(match.group("c").replace("'", '"'))
    return int(match.group("frames")), counters


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """``flowswarm demo --agents 6 --duration 3 --rerun save FILE``: a real distributed run
    (world and six agent processes over Zenoh) with the viewer peer saving a recording."""
    root = tmp_path_factory.mktemp("live")
    out, rrd = root / "run", root / "live.rrd"
    started = time.monotonic()
    demo = subprocess.Popen(
        flowswarm("demo", "--agents", "6", "--duration", "3", "--out", str(out), "--quiet",
                  "--rerun", "save", str(rrd)),
        cwd=REPO, env=environment(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, stderr = finish(demo, 180, "flowswarm demo with a viewer")
    assert demo.returncode == 0, stderr[-2000:]
    assert time.monotonic() - started < 180
    summary = json.loads((out / "summary.json").read_text())
    frames, counters = _viz_counters(out / "viz.log")
    return rrd, summary, frames, counters


@pytest.mark.processes
@pytest.mark.slow
def test_live_viewer_shows_a_real_distributed_run_with_centralized_metrics(live_run):
    """The viewer's recording has the centralized figures (from the world's truth
    messages) in every frame from its first to the last step, the log10 summaries, the
    path flow error, the no-flow line and the agents' network counters."""
    from viz import entities as e

    rrd, summary, frames, counters = live_run
    assert counters.get("truth", 0) > 0, (
        f"the viewer peer saw no truth ({counters}): it subscribed after the run ended "
        "(the world starts without waiting for it)")
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    rows, _, timelines, store, reader = _read(rrd)
    assert {"sim_time", "step"} <= timelines
    assert reader.recordings()[0].recording_id == f"fig2-{summary['config']['runtime']['run_id']}"
    # every truth the viewer got is in the recording, or counted as dropped
    moved = rows[f"/{e.AGENTS}"]
    assert moved == counters["truth"] - counters.get("frames_dropped", 0)
    assert frames in (moved, moved + 1)  # + the final states' frame
    for entity in (*e.FRAME_ENTITIES, "metrics/center_spread"):
        assert rows[f"/{entity}"] == moved, entity
    times = [t for t, _ in _column(store, f"/{e.AGENTS}", "Points2D:positions", True)]
    assert times[-1] == pytest.approx(3.0)
    # the centralized figures: from the first frame to the last, in every row
    for entity in (e.COEF_RMSE, e.FLOW_RMSE, e.FLOW_RMSE_PATH):
        logged = _column(store, f"/{entity}", "Scalars:scalars", True)
        assert logged, entity
        assert logged[0][0] <= times[0] + 0.2, entity
        assert logged[-1][0] == pytest.approx(3.0), entity
        central = np.array([values[-1] for _, values in logged])
        assert np.all(np.isfinite(central)), entity
        assert len(logged[-1][1]) == 6 + 1
    final = summary["final"]["coef_rmse_centralized"]
    ends = [values[-1] for t, values in _column(store, f"/{e.COEF_RMSE}", "Scalars:scalars",
                                                True) if t == pytest.approx(3.0)]
    assert any(v == pytest.approx(final, rel=1e-9) for v in ends), (ends, final)
    # log10 summaries, the path flow error and the no-flow line are there too
    for entity in (e.LOG_COEF_RMSE, e.LOG_FLOW_RMSE_PATH, e.LOG_FLOW_RMSE):
        values = np.array(_column(store, f"/{entity}", "Scalars:scalars"))
        assert len(values) >= moved - 1 and np.all(np.isfinite(values[:, -1])), entity
    zero = np.array(_column(store, f"/{e.LOG_FLOW_RMSE}", "Scalars:scalars"))[:, 3]
    np.testing.assert_allclose(zero, np.log10(summary["final"]["flow_rmse_zero"]), atol=1e-9)
    # the network counters of the agents' states
    sent = _column(store, "/network/sent", "Scalars:scalars")[-1]
    assert len(sent) == 6 and min(sent) > 0
    assert sum(sent) <= summary["network"]["sent"]
    assert rows[f"/{e.NETWORK_TOTAL}"] >= moved - 1
    # the wire series: the frames' edge bytes per agent-step, around the run's figure
    wire = np.array(_column(store, f"/{e.NETWORK_WIRE}", "Scalars:scalars"))[:, 0]
    # (one point per batch of agents' states, every output.metrics_every steps)
    assert len(wire) >= 3 and np.all(wire > 0)
    assert np.median(wire) == pytest.approx(summary["wire"]["edge_bytes_per_agent_step"],
                                            rel=0.02)


@pytest.mark.processes
@pytest.mark.slow
def test_live_viewer_logs_every_truth_it_can(live_run):
    """The world publishes its truth every ``runtime.truth_every`` = 2 steps, five per
    simulated second; the viewer logs every one it gets unless they come faster than
    ``--max-fps`` (10) per wall second, when it drops frames (``frames_dropped``)."""
    from viz import entities as e

    rrd, summary, _, counters = live_run
    rows, _, _, store, _ = _read(rrd)
    truths = counters.get("truth", 0)
    # the viewer followed the run from its first step: nothing was lost on the way
    assert truths == summary["steps_done"] // 2 + 1, (
        f"the viewer got {truths} of the world's {summary['steps_done'] // 2 + 1} truths "
        "(did it subscribe after the run had started?)")
    # what the viewer may log meanwhile: --max-fps frames per wall second, on average
    from flowswarm.cli import build_parser

    max_fps = build_parser().parse_args(["viz"]).max_fps
    if truths > max_fps * (summary["wall_time_s"] + 0.5):
        pytest.skip(f"{truths} truths in {summary['wall_time_s']:.1f} s of wall time: more "
                    f"than the viewer's --max-fps {max_fps:g} lets it log")
    assert counters.get("frames_dropped", 0) == 0, counters
    times = [t for t, _ in _column(store, f"/{e.AGENTS}", "Points2D:positions", True)]
    assert rows[f"/{e.AGENTS}"] >= 5 * (times[-1] - times[0]) + 1, (times, counters)
    assert max(np.diff(times)) == pytest.approx(0.2)


# ------------------------------------------------------------ the viewer's exits


@contextmanager
def _viz_process(run_id: str, port: int, rrd: Path):
    """``flowswarm viz`` listening on 127.0.0.1:``port``, saving to ``rrd``; killed if left."""
    argv = flowswarm("viz", "--scenario", "fig2", "--duration", str(STEPS / 10), "--run-id",
                     run_id, "--listen", f"tcp/127.0.0.1:{port}", "--rerun", "save", str(rrd))
    viz = subprocess.Popen(argv, cwd=REPO, env=environment(), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        yield viz
    finally:
        if viz.poll() is None:
            viz.kill()
            viz.communicate(timeout=10)


def _wait_subscribed(publisher, viz: subprocess.Popen, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not publisher.matching_status.matching:  # the viewer's subscribers are up
        assert viz.poll() is None, viz.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "the viz peer never subscribed"
        time.sleep(0.05)


@pytest.mark.processes
def test_live_viz_stops_on_sigterm_and_closes_its_file(tmp_path):
    import signal

    from agent.keys import Keys, default_prefix
    from agent.transport import Endpoints, open_session

    run_id = f"vizterm-{os.getpid()}"
    port = free_port()
    rrd = tmp_path / "term.rrd"
    with _viz_process(run_id, port, rrd) as viz, open_session(
        Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
    ) as session:
        _wait_subscribed(session.declare_publisher(Keys(default_prefix(run_id)).truth), viz)
        viz.send_signal(signal.SIGTERM)
        stderr = viz.communicate(timeout=15)[1]
    assert viz.returncode == 130, stderr[-2000:]
    assert "interrupted" in stderr
    verify = subprocess.run([_rerun_cli(), "rrd", "verify", str(rrd)], capture_output=True,
                            text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr  # the footer is written: the sink closed


@pytest.mark.processes
def test_live_viz_ends_when_the_world_leaves_without_a_stop(tmp_path):
    from agent.keys import Keys, default_prefix
    from agent.transport import Endpoints, open_session

    run_id = f"vizgone-{os.getpid()}"
    keys = Keys(default_prefix(run_id))
    port = free_port()
    rrd = tmp_path / "gone.rrd"
    with _viz_process(run_id, port, rrd) as viz, open_session(
        Endpoints(connect=(f"tcp/127.0.0.1:{port}",))
    ) as session:
        token = session.liveliness().declare_token(keys.alive("world", 0, 1))
        _wait_subscribed(session.declare_publisher(keys.truth), viz)
        time.sleep(0.3)  # the viewer has seen the token
        token.undeclare()
        stderr = viz.communicate(timeout=15)[1]
    assert viz.returncode == 3, stderr[-2000:]
    assert "the world left without a stop" in stderr


# ------------------------------------------------------------ serve mode


def _listening_addresses(port: int) -> set[str]:
    """Local addresses with a LISTEN socket on ``port`` (from /proc/net/tcp{,6})."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, _, state = line.split()[1:4]
            address, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:
                found.add(address)
    return found


@pytest.mark.processes
def test_serve_mode_binds_loopback_and_a_second_client_receives(tmp_path):
    from simworld.engine import run
    from simworld.truth import build_flow
    from viz.engine_view import engine_observer
    from viz.entities import SwarmLogger
    from viz.sinks import open_recording, stop_process

    said: list[str] = []
    sink = open_recording("serve", "0:0", "flowswarm", "serve-test", announce=said.append)
    receiver = None
    try:
        grpc_port = int(re.search(r":(\d+)/proxy", sink.grpc_url).group(1))
        web_port = int(re.search(r"http://127\.0\.0\.1:(\d+)/", sink.viewer_url).group(1))
        assert said and sink.viewer_url in said[0]
        for port in (grpc_port, web_port):
            assert _listening_addresses(port) == {"0100007F"}, port  # 127.0.0.1 only
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as page:
            assert page.status == 200
            assert b"<html" in page.read().lower()
        spec = _spec(duration=2.0)
        logger = SwarmLogger(sink.recording, spec, build_flow(spec), 5)
        recorded = len(run(spec, observer=engine_observer(logger)).series["t"])
        got = tmp_path / "got.rrd"
        receiver = subprocess.Popen(
            [_rerun_cli(), "--connect", sink.grpc_url, "--bind", "127.0.0.1", "--port",
             str(free_port()), "--save", str(got)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 20
        rows: dict = {}
        while time.monotonic() < deadline and rows.get("/swarm/agents", 0) < recorded:
            time.sleep(0.3)
            if got.exists() and got.stat().st_size:
                try:
                    rows = _read(got)[0]
                except Exception:  # caught mid-write; try again
                    rows = {}
        assert rows.get("/swarm/agents") == recorded
        assert rows.get("/metrics/log10_flow_rmse_path") == recorded
    finally:
        stop_process(receiver)
        sink.close()
    assert sink.process.poll() is not None  # the server stopped with the sink


# ------------------------------------------------------------ modes and CLI


def test_modes_are_checked_and_spawn_needs_a_display(monkeypatch, tmp_path):
    from agent.errors import ConfigError
    from viz.modes import default_mode, parse_mode
    from viz.sinks import open_recording

    assert parse_mode(["save", "x.rrd"]) == ("save", "x.rrd")
    assert parse_mode(["serve"]) == ("serve", None)
    assert parse_mode(["connect", "rerun+http://127.0.0.1:9876/proxy"])[0] == "connect"
    for bad in (["save"], ["nope"], ["serve", "port"], ["connect", "http://x"], ["off", "y"]):
        with pytest.raises(ConfigError):
            parse_mode(bad)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert default_mode(tmp_path) == ("save", str(tmp_path / "recording.rrd"))
    with pytest.raises(ConfigError, match="display"):
        open_recording("spawn")
    assert open_recording("off").recording is None


def test_viz_and_report_commands_parse(tmp_path):
    from agent.errors import ConfigError
    from flowswarm.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["viz", "--rerun", "serve", "0:0", "--focus-agent", "3",
                              "--connect", "tcp/127.0.0.1:7447", "--set", "consensus.rounds=5"])
    assert args.rerun == ["serve", "0:0"] and args.focus_agent == 3 and callable(args.handler)
    args = parser.parse_args(["report", str(tmp_path), "--out", str(tmp_path / "png")])
    with pytest.raises(ConfigError, match="not a run directory"):
        args.handler(args)


def test_a_flow_that_turns_is_drawn_as_it_is_at_each_time(tmp_path):
    """fig2-turn: the grey true-flow arrows are on the timeline, turned after the turn."""
    from simworld.engine import run
    from simworld.truth import build_flow
    from viz.engine_view import engine_recording

    spec = _spec("fig2-turn", 2.0, ["flow.turn={at=1.0,degrees=90.0}"])
    path = tmp_path / "turn.rrd"
    with engine_recording(spec, ["save", str(path)], tmp_path) as observer:
        run(spec, observer=observer)
    _, _, _, store, _ = _read(path)
    vectors = _column(store, "/flow/true", "Arrows2D:vectors", True)
    assert vectors, "the true flow is logged on the timeline"
    before = np.array(next(v for t, v in vectors if t < 1.0))
    after = np.array(next(v for t, v in vectors if t >= 1.0))
    assert build_flow(spec).changes
    # turned by 90 degrees: each arrow's (u, -v) screen vector rotates with the flow
    u0 = before[:, 0] - 1j * before[:, 1]
    u1 = after[:, 0] - 1j * after[:, 1]
    np.testing.assert_allclose(u1, 1j * u0, atol=1e-5)
