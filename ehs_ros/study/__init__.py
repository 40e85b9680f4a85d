"""Studies of the loop: the paper's reproduction, the sampling sweep, and comparisons of runs.

One job per module, shared by ``ehs-ros reproduce``, ``sweep``, ``compare`` and ``evaluate``:

- :mod:`.scenarios` — the paper's scenarios (msgs_config/scenarios.yaml), its published
  numbers (msgs_config/paper_results.yaml) and the validation of the studies' options;
- :mod:`.scoring` — the metric set every study reports (on top of :func:`ehs_ros.metrics.summarize`);
- :mod:`.running` — one simulated run per (scenario, law);
- :mod:`.traces` — reduction of full-rate series to figure traces (min/max envelopes);
- :mod:`.report` — the one report layer: table columns, text/Markdown/CSV tables, JSON, the
  self-contained HTML report;
- :mod:`.sweep` — accuracy against the control period;
- :mod:`.comparison` — recorded (or simulated) runs side by side on a common time axis.

A new metric is one line in :mod:`ehs_ros.metrics` (or :mod:`.scoring`); a new table column
is one entry of :data:`.report.METRIC_COLUMNS`, which every command's table uses.
"""
