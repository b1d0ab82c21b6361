"""Campaigns: many scenes (sizes L, Sigma or fractions, protocols) from one TOML file.

A campaign file holds a base scene and members; every member expands into
runs (one per size and per Sigma / fraction), each a full scene validated by
:func:`epm_mpi.scene.validate` before anything runs. The file format is in
docs/campaigns.md. Each run writes ``DIR/<member>_L<L>[_sigma<S>|_fraction<f>].h5``.

``campaign run`` runs the members one after another, each with every rank
(``ensemble.run_to_file``): a finished output is skipped (after checking that
it holds the same scene), an interrupted run resumes from its checkpoint, and
``DIR/campaign_log.json`` records wall time and core-hours per run session. A member with ``branch = true``
equilibrates once per size and Sigma (``DIR/equilibration/<run>.state.h5``, epm_mpi.branching) and its
realisations branch from that state.

One module per verb; this package re-exports their public names (``campaign.load``, ...):

* :mod:`.spec` -- the campaign file and its validation (``parse``, ``load``, ``CampaignError``, ``Run``,
  ``Campaign``, the per-size values);
* :mod:`.plan` -- ``campaign plan``: the cost model's estimates and the plan table;
* :mod:`.status` -- what an output, checkpoint or state file holds (``status``, ``output_mismatch``), read by
  the run, the plan, the report and the Sigma_c resolution;
* :mod:`.execute` -- ``campaign run`` and its log (``run_campaign``, ``read_log``, ``output_core_hours``, ...);
* :mod:`.jobs` -- ``campaign jobs``: the batch job scripts and chunks;
* :mod:`.fit` -- ``campaign fit``: the exponent table, drift, stationarity, core-hours per row;
* :mod:`.report` -- ``campaign report``: estimated against actual core-hours;
* :mod:`.sigma_c` -- Sigma relative to Sigma_c: the waiting runs resolved from the campaign's extremal
  member (``resolve_sigma_c``, the record ``DIR/sigma_c.json``).
"""
from .spec import (CAMPAIGN_KEYS, EQUILIBRATION_DIR, FIXED_STRESS_RECORD, MEMBER_KEYS, OWNED, RULES, TOP_KEYS,
                   Campaign, CampaignError, Run, load, parse)
from .status import equilibration_status, output_mismatch, status
from .execute import (LOG_NAME, MismatchError, actual_core_hours, equilibration_core_hours, output_core_hours,
                      read_log, run_campaign, run_equilibrations, session_state, write_log)
from .plan import estimates, families, format_plan, plan_rows
from .report import format_report, report_rows
from .jobs import (SCHEDULERS, chunk_output, chunks, equilibration_tasks, job_tasks, task_ranks, walltime_of,
                   write_jobs)
from .sigma_c import RECORD_NAME as SIGMA_C_RECORD
from .sigma_c import resolve as resolve_sigma_c
from .fit import (TABLE_NAMES, attach_core_hours, attach_core_hours_of, drop_smallest, finished_outputs, format_fit_markdown,
                  format_fit_text, missing_outputs, paper_rows, stationarity, table)

__all__ = ["CAMPAIGN_KEYS", "EQUILIBRATION_DIR", "FIXED_STRESS_RECORD", "MEMBER_KEYS", "OWNED", "RULES", "TOP_KEYS",
           "Campaign", "CampaignError", "Run", "load", "parse",
           "LOG_NAME", "MismatchError", "actual_core_hours", "equilibration_core_hours", "equilibration_status",
           "run_equilibrations", "output_core_hours", "output_mismatch", "read_log",
           "run_campaign", "session_state", "status", "write_log",
           "estimates", "families", "format_plan", "plan_rows",
           "format_report", "report_rows",
           "SCHEDULERS", "chunk_output", "chunks", "equilibration_tasks", "walltime_of", "job_tasks", "task_ranks",
           "write_jobs",
           "TABLE_NAMES", "attach_core_hours", "attach_core_hours_of", "drop_smallest", "finished_outputs", "format_fit_markdown",
           "format_fit_text", "missing_outputs", "paper_rows", "stationarity", "table", "SIGMA_C_RECORD", "resolve_sigma_c"]
