"""idol-rl: a TorchRL-based reward-learning framework for the IDOL driving planner."""

import os

# torch's OpenMP worker threads spin while they wait for work. On a machine whose cores
# other busy processes share, every parallel op then waits for a descheduled spinner: a
# 2-thread PDMScorer call took 11.0 s instead of 0.45 s (load ~3 on 2 cores). Waiting
# threads that sleep cost nothing measurable. This is only a default (an explicit
# OMP_WAIT_POLICY wins) and it takes effect when idol_rl is imported before torch, as the
# `idol-rl` command and the benchmarks do; it changes speed, never results.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
