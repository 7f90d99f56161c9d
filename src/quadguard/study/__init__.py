"""Studies built on single runs: one run written to a folder
(:mod:`~quadguard.study.run`), controller comparisons (:mod:`~quadguard.study.compare`)
and batched Monte Carlo sweeps (:mod:`quadguard.study.sweep`)."""
