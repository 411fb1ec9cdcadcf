"""``flowswarm bench heals``: does the swarm heal after a stalled or a crashed agent?

Six agents on the fig2 ring, 150 s, seed 3, as real processes (``flowswarm demo``).
Two faults, in lockstep and in realtime, under flooding and under the default PI:

- **stall**: agent 3's process is stopped (SIGSTOP) for 20 s once the run has
  passed step 300, then continued (SIGCONT): it kept its old state;
- **crash**: ``faults.crashes = [{agent = 3, at = 30.0, restart = 40.0}]``: killed,
  and a new process started 10 s later.

Printed per case: the final ``estimate_gap`` and ``estimate_disagreement``, the
worst agent's path flow error over the centralized filter's, the incidents the
run listed, and the verdict against the issue's bounds (flooding: disagreement <=
1e-6 and worst/centralized <= 1.05; PI: worst/centralized <= 1.2).
A host's link outage needs network namespaces (root): that case is the test
``tests/test_multihost.py::test_a_host_cut_off_for_40_s_comes_back_and_the_others_never_waited``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from flowswarm.bench.common import descendants, machine, rounded
from simworld.progress import CaseProgress

METHODS = ("flooding", "pi")
CLOCKS = ("lockstep", "realtime")
FAULTS = ("stall", "crash")
STALL_AFTER_STEP = 300
STALL_SECONDS = 20.0
#: what each method must end within (docs/benchmarks.md, "Heals")
BOUNDS = {"flooding": {"estimate_disagreement": 1e-6, "worst_over_centralized": 1.05},
          "pi": {"worst_over_centralized": 1.2}}


def _agent_pid(root: int, agent: int) -> int | None:
    for pid in descendants(root):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in argv and b"--id" in argv and \
                argv[argv.index(b"--id") + 1] == str(agent).encode():
            return pid
    return None


def _reached(out: Path) -> int:
    try:
        return int(json.loads((out / "summary.json").read_text()).get("reached_step", 0))
    except (OSError, ValueError):
        return 0


def _case(method: str, clock: str, fault: str, duration: float, out: Path) -> dict:
    argv = [sys.executable, "-m", "flowswarm", "demo", "--scenario", "fig2", "--agents", "6",
            "--duration", f"{duration:g}", "--seed", "3", "--out", str(out), "--quiet",
            "--rerun", "off", "--clock", clock, "--set", f"consensus.method={method}"]
    if fault == "crash":
        argv += ["--set", "faults.crashes=[{agent=3,at=30.0,restart=40.0}]"]
    demo = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        if fault == "stall":
            stall_at = min(STALL_AFTER_STEP, int(duration * 10) // 3)
            while _reached(out) < stall_at and demo.poll() is None:
                time.sleep(0.2)
            pid = _agent_pid(demo.pid, 3)
            if pid is not None:
                os.kill(pid, signal.SIGSTOP)
                time.sleep(STALL_SECONDS)
                os.kill(pid, signal.SIGCONT)
        _, stderr = demo.communicate(timeout=1800)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
    if demo.returncode != 0:
        return {"method": method, "clock": clock, "fault": fault,
                "failed": f"rc {demo.returncode}: {stderr.strip()[-200:]}"}
    summary = json.loads((out / "summary.json").read_text())
    final = summary["final"]
    row = {
        "method": method, "clock": clock, "fault": fault,
        "estimate_gap": rounded(final.get("estimate_gap"), 3),
        "estimate_disagreement": rounded(final.get("estimate_disagreement"), 3),
        "worst_over_centralized": rounded(summary["ratios"].get("flow_rmse_path_worst"), 4),
        "incidents": [f"{i['kind']} {i.get('agent', '')}".strip() for i in summary["incidents"]],
        "snapshots_adopted": summary["network"].get("snapshots_adopted", 0),
    }
    row["healed"] = all(row[name] is not None and row[name] <= bound
                        for name, bound in BOUNDS[method].items())
    return row


def _shown(value: float | None, style: str = ".2g") -> str:
    return "n/a" if value is None else format(value, style)


def bench(repeat: int = 1, quick: bool = False) -> str:
    """The table of every case (``quick``: flooding, lockstep, 90 s runs)."""
    cases = [(m, c, f) for m in METHODS for c in CLOCKS for f in FAULTS]
    duration = 90.0 if quick else 150.0
    if quick:
        cases = [(m, c, f) for m, c, f in cases if m == "flooding" and c == "lockstep"]
    progress = CaseProgress("bench heals", len(cases))
    rows = []
    with tempfile.TemporaryDirectory(prefix="flowswarm-heals-") as scratch:
        for method, clock, fault in cases:
            progress(f"{method} {clock} {fault}")
            rows.append(_case(method, clock, fault, duration, Path(scratch) / f"{method}-"
                              f"{clock}-{fault}"))
    lines = [json.dumps({"machine": machine(), "duration_s": duration}),
             "| method | clock | fault | estimate gap | disagreement | worst/centralized "
             "| snapshots | incidents | healed |", "| --- | --- | --- | --- | --- | --- | --- | "
             "--- | --- |"]
    for row in rows:
        if "failed" in row:
            lines.append(f"| {row['method']} | {row['clock']} | {row['fault']} | failed: "
                         f"{row['failed']} | | | | | |")
            continue
        lines.append(
            f"| {row['method']} | {row['clock']} | {row['fault']} | "
            f"{_shown(row['estimate_gap'])} | {_shown(row['estimate_disagreement'])} | "
            f"{_shown(row['worst_over_centralized'], '.4f')} | "
            f"{row['snapshots_adopted']} | {', '.join(row['incidents'])} | "
            f"{'yes' if row['healed'] else 'NO'} |")
    return "\n".join(lines)
