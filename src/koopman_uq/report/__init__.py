"""Tables, figures and report.md rendered from a run folder (never by recomputing)."""

from koopman_uq.report.figures import (
    plot_evaluation,
    plot_phase_plane,
    plot_predictions,
    plot_radius_vs_error,
    write_figures,
)
from koopman_uq.report.report import render_report, verdict, write_report
from koopman_uq.report.tables import Table, certification_table, evaluation_table, table_one, write_tables

__all__ = [
    "Table", "certification_table", "evaluation_table", "plot_evaluation", "plot_phase_plane",
    "plot_predictions", "plot_radius_vs_error", "render_report", "table_one", "verdict", "write_figures",
    "write_report", "write_tables",
]
