"""Robustness campaigns: grids and seeded Monte Carlo over laws, gains, tau, derivative source,
scenario and plant parameters, run on Dask (local cluster or a cluster's scheduler), cached
per run, reported in one table and an HTML report.

- :mod:`.spec`: the YAML spec, validated and expanded into runs (each with a config hash);
- :mod:`.runner`: one run on a worker (compiled loop, metrics in pieces);
- :mod:`.engine`: the Dask engine and the per-run result cache;
- :mod:`.study`: a campaign end to end, the results table (Parquet or CSV);
- :mod:`.report`: the self-contained HTML report;
- :mod:`.tune`: gain tuning through the same engine.
"""
