"""The old import path of :mod:`rig.sim.synthetic_session`, kept only for the benchmarks in
``bench/`` (``bench_template.py``, ``bench_dataset.py``); new code imports
:mod:`rig.sim.synthetic_session`."""

from rig.sim.synthetic_session import SimSessionConfig, simulate_session

__all__ = ["SimSessionConfig", "simulate_session"]
