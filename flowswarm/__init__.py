"""flowswarm: distributed flowfield estimation and circular-formation control.

This top-level package holds the command line (:mod:`flowswarm.cli`, one
argparse tree for every process) and the Python API for embedding, because
both sit above the four layers (``topologies`` < ``agent`` < ``simworld`` <
``viz``) and may use all of them, while none of those may import it::

    import flowswarm

    spec = flowswarm.load_spec("fig2", ["consensus.method=finite_time"], seed=3)
    result = flowswarm.run_sim(spec)
    print(result.summary["final"]["coef_rmse_centralized"])

- :class:`RunSpec`, :func:`load_spec`, :func:`spec_from_dict`, :func:`dump` -- the run
  description (``docs/configuration.md``);
- :func:`run_sim` -- the whole swarm in this process, returning a
  :class:`~simworld.recorder.RunResult` (``summary`` as in ``summary.json``,
  ``series`` as in ``timeseries.npz``);
- :func:`run_step`, :func:`initial_state`, :class:`Fix` -- one agent's step
  (the note's Table 1) over any :class:`~agent.exchange.Exchange`, for a vehicle
  of your own; :func:`run_realtime_step` is the same step for a vehicle on a
  clock (it steers first, then runs the rounds).
"""

from __future__ import annotations

import os

# One BLAS thread unless told otherwise, set before numpy loads: the matrices here are
# small, and a second thread per process costs far more than it gives on a machine
# whose cores the swarm's processes already share (measured: fig3 15x slower under load)
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

from agent import __version__  # noqa: E402
from agent.exchange import Exchange, InMemoryExchange, Outgoing, Received  # noqa: E402
from agent.spec import RunSpec, dump, load_spec, spec_from_dict  # noqa: E402
from agent.step import AgentState, Fix, initial_state, run_realtime_step, run_step  # noqa: E402
from simworld.engine import run as run_sim  # noqa: E402
from simworld.recorder import RunResult  # noqa: E402

__all__ = [
    "AgentState", "Exchange", "Fix", "InMemoryExchange", "Outgoing", "Received", "RunResult",
    "RunSpec", "__version__", "dump", "initial_state", "load_spec", "run_realtime_step",
    "run_sim", "run_step", "spec_from_dict",
]
