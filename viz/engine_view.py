"""Rerun logging of in-process runs (``flowswarm sim --rerun MODE [TARGET]``).

:func:`engine_recording` opens the sink and yields an observer for
:func:`simworld.engine.run` that logs the same entities as the live viewer
(:mod:`viz.entities`); ``None`` when nothing is to be recorded. With
``serve``, a run that ended normally keeps serving until Ctrl-C, since an
in-process run is over long before anyone opens the page.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from agent.spec import RunSpec
from simworld.truth import build_flow
from viz.blueprint import for_run
from viz.entities import Frame, SwarmLogger
from viz.sinks import open_recording, parse_mode


def engine_observer(logger: SwarmLogger, steps: int | None = None):
    """An observer for :func:`simworld.engine.run` that logs every recorded step.

    Returns ``observer(step, t, truth, agents, centralized_estimate, latest)``;
    the last frame (step ``steps``, default the run's) refreshes the maps and flushes.
    """
    last = logger.spec.steps if steps is None else steps

    def observe(step, t, truth, agents, centralized_estimate, latest) -> None:
        final = step >= last
        logger.log(Frame(
            step=step, t=t, positions=truth.position, headings=truth.heading,
            estimates=agents.estimate, centralized=centralized_estimate,
            agent_centres=agents.centre, metrics=latest, final=final,
        ))
        if final:
            logger.flush()

    return observe


@contextmanager
def engine_recording(spec: RunSpec, rerun: list[str] | None, run_dir: Path,
                     focus_agent: int | None = None, hold_serve: bool = True) -> Iterator:
    """Open the ``--rerun`` sink for an in-process run and yield its observer.

    Yields ``None`` (log nothing) when ``rerun`` is empty or ``off``; the sink
    is closed (file footer written, server stopped) on exit.
    """
    if not rerun:
        yield None
        return
    mode, target = parse_mode(rerun)
    if mode == "off":
        yield None
        return
    flow = build_flow(spec)
    focus = spec.focus_agent if focus_agent is None else focus_agent
    sink = open_recording(mode, target, "flowswarm", f"{spec.scenario}-sim",
                          blueprint=for_run(spec, flow, focus))
    try:
        yield engine_observer(SwarmLogger(sink.recording, spec, flow, focus))
        if mode == "serve" and hold_serve:
            _hold(sink)
    finally:
        sink.close()


def _hold(sink) -> None:
    print(f"run finished; still serving {sink.viewer_url} -- Ctrl-C to stop", file=sys.stderr,
          flush=True)
    try:
        while sink.process is not None and sink.process.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
