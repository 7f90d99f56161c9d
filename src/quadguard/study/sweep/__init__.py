"""Batched Monte Carlo sweeps: draws (:mod:`.params`), the vmapped closed loop
(:mod:`.batch`), the chunked driver on Dask (:mod:`.runner`), the result store
(:mod:`.store`) and the report (:mod:`.report`)."""
