"""Analysis: saturated closed loops, limit cycles, the describing function, robustness, reports."""

from ._report import Report, ReportFigure, ReportTable, prepare_output_dir

__all__: list[str] = ["Report", "ReportFigure", "ReportTable", "prepare_output_dir"]
