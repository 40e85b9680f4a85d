"""The reproduction of the seed paper's section 4 and the sampling-period sweep.

The library lives in :mod:`ehs_ros.study` (one module per job: scenarios, scoring, running,
traces, report, sweep, comparison); this module gathers its names under the one import
``from ehs_ros import reproduction as rp`` that the commands and older code use.
"""

from __future__ import annotations

from .study.report import (REPRODUCE_COLUMNS, TABLE_COLUMNS, Column, METRIC_COLUMNS, Section,  # noqa: F401
                           _fmt, claims_markdown, comparison_rows, csv_table, finite_or_none, format_tau,
                           headline_ratios, html_figure, html_report, html_table, markdown_block, markdown_table,
                           paper_headline_ratios, reproduction_json, text_table, write_html, write_json)
from .study.running import (DEFAULT_MAX_SUBSTEP_S, LawRun, run_law, run_metrics,  # noqa: F401
                            run_scenario, solver_description, solver_label)
from .study.scenarios import (DEFAULT_LAWS, PAPER_LAWS, PaperNumbers, Scenario, check_period,  # noqa: F401
                              check_tolerance, load_law_gains, load_paper_results, load_scenarios,
                              match_scenario, parse_laws, parse_taus, select_scenario, select_scenarios)
from .study.scoring import CONVERGENCE_TOLERANCES_M, series_metrics  # noqa: F401
from .study.sweep import (CHAIN_DURATION_S, CHAIN_INITIAL_ERROR_M, CHAIN_WINDOW_START_S,  # noqa: F401
                          DEFAULT_FIT_MAX_ERROR_M, DEFAULT_SWEEP_DURATION_S, DEFAULT_SWEEP_TAUS_S,
                          DEFAULT_SWEEP_WINDOW_START_S, LawSweep, SlopeFit, check_sweep_window,
                          fit_loglog_slope, steady_state_errors, sweep_chain, sweep_law, sweep_markdown)
from .study.traces import (DEFAULT_FIGURE_POINTS, DETAIL_MIN_SAMPLES, DETAIL_WINDOW_S,  # noqa: F401
                           TRANSIENT_WINDOW_S, Envelope, FigureTraces, envelope, reduce_for_figures,
                           reduce_series)
