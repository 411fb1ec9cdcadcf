"""Rerun streaming and report figures of flowswarm runs.

- :mod:`viz.entities`  the entities of one swarm frame (:class:`~viz.entities.SwarmLogger`),
  shared by the live viewer and in-process runs
- :mod:`viz.blueprint` the dashboard layout
- :mod:`viz.sinks`     where a recording goes: save, serve, connect, spawn, off
- :mod:`viz.node`      ``flowswarm viz``: a subscribe-only Zenoh peer
- :mod:`viz.report`    ``flowswarm report``: PNG figures (needs the ``report`` extra)
- :mod:`viz.engine_view` Rerun logging of in-process runs (``flowswarm sim --rerun``)
- :mod:`viz.modes`   the ``--rerun`` option, checked without importing Rerun
- :mod:`viz.sweep_report` ``flowswarm report`` of a sweep directory
"""
